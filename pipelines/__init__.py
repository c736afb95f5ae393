"""The `tlocr` command: simulate, generate, train, optimise and query, tracked in MLflow."""

from pipelines.cpu_kernels import pin_cpu_kernels

pin_cpu_kernels()  # before anything loads numpy, OpenBLAS or torch (pipelines.cpu_kernels)
