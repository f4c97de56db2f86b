description: >-
  Affine warps (paper Table 1 baseline, supplement): the right view is the image sheared
  horizontally, disparity linear in y from s_top to s_bottom (larger ~ U[0, d_max], smaller
  ~ U[0, larger]), both views cropped to remove the black border. It has no depth step: the geometry needs no depth.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - synthesis:
      method: affine
      d_max: 225.0
      top_larger_probability: 0.5
      min_size: [608, 320]
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
