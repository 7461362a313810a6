"""Weight files; the PyTorch side of `crate/src/io/`."""
