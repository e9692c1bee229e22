"""The matching-cost kernels of the built-in PatchMatch, one protocol (``base.CostKernel``):
``torch.TorchKernel`` (PyTorch, CPU and CUDA, the reference) and ``native.NativeKernel``
(``ncc.c`` on the CPU, built on first use)."""
