"""Example moedrive plugin. Importing ``moedrive_example_plugin.parts`` registers its parts."""
