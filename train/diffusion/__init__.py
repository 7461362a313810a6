"""The diffusion schedules Stage II samples with (no network inside); the
PyTorch mirror of `crate/src/diffusion/`."""
