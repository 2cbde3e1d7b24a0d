"""Training plumbing shared by ``lsp-train`` and ``fumet-train``: process groups, RNG, checkpoints."""
