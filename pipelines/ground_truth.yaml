description: >-
  Right views from depth files instead of a network, e.g. ground-truth pixel disparity (KITTI,
  Middlebury) used as is: no random scale, no sharpening. The manifest gives the files:
  depth: {precomputed: {pattern: "disp/{stem}.png", kind: disparity, scale: 0.00390625}}.
steps:
  - images: {min_size: [608, 320], max_long_side: 1280, background_decode: reduced}
  - depth: {model: precomputed, precomputed: {pattern: "{stem}.npy", kind: disparity}}
  - synthesis: {method: mfs, sharpen: false, fill: background}
  - encode: {png_encoder: isal, png_level: 1, disparity_precision: 1/256}
