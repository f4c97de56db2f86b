description: >-
  SVSM selection module (paper Table 1 baseline, supplement; after Luo et al. 2018): the mono
  disparity (scaled as mfs, not sharpened) as a one-hot volume over integer disparities; the right
  view is the weighted sum of shifted images; holes filled as mfs.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - depth: {model: builtin, batch_size: 4}
  - synthesis: {method: svsm, rule: paper, max_disparity: null, normalise: max, fill: background}
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
