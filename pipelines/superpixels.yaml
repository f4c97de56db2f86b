description: >-
  Random superpixels (paper Table 1 baseline, supplement): a random disparity plane, Felzenszwalb
  superpixels made foreground (p = 0.6) at their mean plane disparity + U[0, 64], clipped to
  [0, 225], then the mfs forward warp and background fill. Needs mfsgen[baselines]. It has no depth
  step: the geometry needs no depth.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - synthesis:
      method: superpixels
      scale: [50.0, 200.0]
      sigma: [0.0, 1.0]
      min_size: [75, 275]
      plane_a: [-0.025, 0.025]
      plane_b: [0.3, 0.4]
      plane_c: [15.0, 20.0]
      plane_reference_height: 480
      foreground_probability: 0.6
      foreground_offset: [0.0, 64.0]
      d_max: 225.0
      fill: background
      discontinuity: 2.0
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
