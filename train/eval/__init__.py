"""Evaluations and measurements on the training side: the metrics
(`metrics`), Stage I's and Stage II's evaluations on a split (`stage1`,
`stage2`), FLOP counts (`flops`) and two diagnoses (`vae_sharpness`,
`composite_oracle`). The official figures come from `egopm eval`
(`crate/src/eval/`)."""
