description: >-
  Ablation (paper Table 4): the paper's method without depth sharpening, so flying pixels at
  depth edges are warped as they are.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - depth: {model: builtin, batch_size: 4}
  - synthesis: {method: mfs, rule: paper, sharpen: false, fill: background}
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
