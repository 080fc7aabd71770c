"""``moedrive study``: multi-seed ablations driven closed loop, analysed with a mixed model of the design.

``cli`` is the study's preset of the pipeline (:mod:`moedrive.pipeline`): ``training`` its multirun and the
runs it reuses, ``plan`` the power and cost of ``--plan``. ``stats`` holds the statistics (``analyse``: REML
variance components in ``mixed_model``, Satterthwaite t intervals, Holm, power in ``power``), ``uncertainty``
the U(x) analysis (its rank correlation in ``spearman``), and ``report`` builds ``report.json``, written with
``markdown`` (``report.md``) and ``plots``. See docs/study.md.
"""
