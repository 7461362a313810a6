"""The peer benchmark (`bash scripts/bench.sh --peers`): the shipped
student's Stage II modules exported to ONNX with the real inputs of one
prediction, timed in onnxruntime beside egopm natively (`export`, `native`)
and in onnxruntime-web beside egopm's wasm (`bench/peers.mjs`)."""
