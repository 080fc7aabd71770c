"""moedrive's command line (``moedrive``): Lightning's verbs through Hydra, plus tools."""

#: Lightning's verbs, run through Hydra (moedrive.cli.hydra_app); everything else is a tool.
VERBS = ("fit", "validate", "test", "predict")
#: The verbs that evaluate a checkpoint (``ckpt_path=``): their model and data come from it.
EVAL_VERBS = ("validate", "test", "predict")
