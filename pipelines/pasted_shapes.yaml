description: >-
  Random pasted shapes (paper Table 1 baseline, supplement; after Mayer et al. 2018): an affine
  warp with d_max = 50, then U{0..10} regions of other images (rectangles, partial ellipses,
  polygons, thin objects) pasted as nearer fronto-parallel layers in both views. It has no depth step: the
  geometry needs no depth.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - synthesis:
      method: pasted_shapes
      d_max: 50.0
      top_larger_probability: 0.5
      min_size: [608, 320]
      max_patches: 10
      shape_disparity_max: 225.0
      box: [0.1, 0.9]
      full_ellipse_probability: 0.75
      ellipse_axes: [0.1, 0.9]
      polygon_sides: [3, 20]
      polygon_spikiness: 0.8
      polygon_irregularity: 0.5
      polygon_radius: [0.01, 0.3]
      thin_minor: [0.001, 0.025]
      thin_major: [0.1, 0.5]
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
