# No callbacks beyond Lightning's own defaults (its checkpoint in <run dir>/checkpoints/, a progress bar).
