"""One experiment pipeline in the embedded simulator: record -> index -> train -> test -> drive -> report.

:mod:`moedrive.pipeline.stages` holds the stages, :mod:`moedrive.pipeline.recipe` the training recipe,
:mod:`moedrive.pipeline.pool` the process pool of the closed loop and :mod:`moedrive.pipeline.runner` the one
way the package runs a moedrive verb in a subprocess. ``moedrive demo`` (:mod:`moedrive.demo`) and
``moedrive study`` (:mod:`moedrive.study.cli`) are two presets of it, each with its own report.
"""
