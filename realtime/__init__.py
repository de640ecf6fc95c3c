"""The engine: audio sources, streaming features, ONNX stepping, smoothing, OSC out. Never imports torch."""
