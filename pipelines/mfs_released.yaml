description: >-
  The paper's method with the released code's scale rule: s ~ U[50, 192] px, with p = 0.01
  s ~ U[201.6, 220.8] (SPEC §1.2).
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - depth: {model: builtin, batch_size: 4}
  - synthesis: {method: mfs, rule: released, sharpen: true, fill: background}
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
