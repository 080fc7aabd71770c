"""The embedded closed-loop simulator: highway-env scenarios, a privileged expert, a recorder writing the
Bench2Drive clip format, and the closed-loop evaluation (``moedrive sim record`` / ``moedrive drive``)."""
