description: >-
  Right views from depth files instead of a network, e.g. ground-truth pixel disparity (KITTI,
  Middlebury) used as is: no random scale, no sharpening. The manifest gives the files:
  depth: {precomputed: {pattern: "/data/dense_disp/{stem}.png", kind: disparity, scale: 0.00390625}}
  (KITTI's 16-bit format; a relative pattern starts at each input's root; dense maps: a sparse
  LiDAR map, as KITTI's own ground truth, fails as depth.invalid).
extends: mfs
settings:
  depth: {model: precomputed, precomputed: {pattern: "{stem}.npy", kind: disparity}}
  synthesis: {sharpen: false}
