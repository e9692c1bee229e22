"""The matching-cost kernels of the built-in PatchMatch: PyTorch and native C."""
