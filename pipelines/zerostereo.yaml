description: >-
  ZeroStereo-style (Wang et al., ICCV 2025; github.com/Windsrain/ZeroStereo, MIT): inverse depth
  min-max normalised, width-relative scale s in (0.05, 0.15) W with p = 0.8, (0, 0.05) W or
  (0.15, 0.20) W with p = 0.1 each (its generate_disparity as written; a misspelt variable keeps
  its released data's s in (0.05, 0.15) W, docs/synthesis.md), disparity dilated with a 3x3 ellipse
  before sharpening, occlusions filled by an inpainting network (ZeroStereo fine-tunes Stable
  Diffusion; here LaMa from the zoo: `mfsgen models pull lama`, or `--set synthesis.fill=inpaint`
  for the weight-free depth-aware fill). Its depth model is Depth Anything V2 large (set
  depth.model: depth_anything_v2_large, a non-commercial licence); like every shipped pipeline
  this one names the builtin model. Like ZeroStereo's generate_mono.py it also predicts each
  mirrored image and stores the flip-consistency confidence (conf.png) for its loss.
extends: mfs
settings:
  depth: {flip_consistency: true}
  synthesis: {rule: zerostereo, normalise: minmax, dilate: true, fill: inpaint_model, inpaint_model: lama}
