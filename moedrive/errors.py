"""The one exception family the CLI turns into a single ``moedrive: error: ...`` line (exit status 2).

Kept free of heavy imports so that ``moedrive --help`` and the light tools can catch it without importing
Hydra, Lightning or torch.
"""

from __future__ import annotations


class UserError(ValueError):
    """A command line, config or file the user can fix; the message is one line naming the key or file."""
