"""``moedrive study``: multi-seed ablations driven closed loop, with bootstrap intervals and paired tests.

``cli`` runs the study, ``stats`` holds the statistics (scipy.stats), ``uncertainty`` the U(x) analysis and
``report`` writes ``report.md`` / ``report.json``. See docs/study.md.
"""
