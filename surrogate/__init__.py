"""PyTorch ensemble surrogate from ring design to friction and oil film, with uncertainty."""
