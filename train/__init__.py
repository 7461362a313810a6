"""egopm's training side: data windows, tokenizer and (as they land) the
PyTorch mirrors of the Rust modules. Modules mirror `crate/src` name for name."""
