"""The ONNX layer every stage's networks share (depth, inpainting, stereo): tensors.py (signatures,
the dtype table, layouts, normalisations), sizes.py (the size rules: fixed, multiple, pad),
runtime.py (providers, sessions, I/O binding), network.py (OnnxNetwork: a spec bound to its
graph's tensor roles, pickled without its session; inline or pass mode) and download.py (the
model cache, digests, verified downloads through pooch)."""
