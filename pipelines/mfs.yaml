description: >-
  The paper's method (Watson et al. 2020, §3): monocular depth, disparity with a random scale
  s ~ U[50, 225] px, depth sharpening, forward warp (nearest wins), colour-matched background fill.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - depth: {model: builtin, batch_size: 4}
  - synthesis: {method: mfs, rule: paper, sharpen: true, fill: background}
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
