"""The models of Ego-PM (paper, Method; Figure 2): the small CLIP (Φ_V, ψ),
the tokenizer, Stage I (`stage1/`: CoSMo, the action intent encoder and
decoder, the blind baseline) and Stage II (`stage2/`: the condition fusion
with causal cross-attention, the UNet, the VAE). The PyTorch mirrors of
`crate/src/model/`, name for name; each trainer sits beside its model."""
