"""Closed-loop agents for external simulators (the Bench2Drive / CARLA leaderboard agent).

Nothing in this package imports CARLA or the leaderboard at import time; see
:mod:`moedrive.agents.leaderboard_compat`.
"""
