"""``moedrive study``: multi-seed ablations driven closed loop, analysed with a mixed model of the design.

``cli`` runs the study (and ``--plan`` its power), ``stats`` holds the statistics (``analyse``: REML variance
components, Satterthwaite t intervals, Holm, power), ``uncertainty`` the U(x) analysis and ``report`` writes
``report.md`` / ``report.json``. See docs/study.md.
"""
