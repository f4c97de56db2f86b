description: >-
  The paper's method with four views per image for multi-baseline training (as S3, arXiv
  2508.10838, trains a teacher and a student on different baselines): besides the right view
  (baseline 1.0, right.png), a view as far to the left of the source (-1.0), one half-way to the
  right view (0.5) and one twice as far (2.0), all from the one sharpened disparity and filled from
  the one background image. Baselines are multiples of the drawn scale s (docs/synthesis.md,
  "Many views"); every pair of views is a labelled stereo pair (docs/loader.md, "Many views").
extends: mfs
settings:
  synthesis: {views: [-1.0, 0.5, 1.0, 2.0]}
