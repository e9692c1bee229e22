"""Evaluation against ground truth: one module per ``colmask eval KIND`` (masks, sparse, dense)."""
