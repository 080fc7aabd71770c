"""moedrive's test plugin. Importing ``moedrive_test_plugin.parts`` registers its parts."""
