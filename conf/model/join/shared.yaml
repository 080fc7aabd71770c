# @package model
# One join MLP shared by the router and every expert (F -> 512 -> 512 -> 256); experts are the GRU decoder and
# heads only and the router reads the 256-d join output. Cheaper; the base of the geminus_lora experiment.
join: [512, 512, 256]
