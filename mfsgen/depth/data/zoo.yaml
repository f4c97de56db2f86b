# The model zoo: the ONNX networks `mfsgen models pull NAME` downloads (docs/depth.md, "Zoo";
# docs/inpaint.md, "Zoo"). Read once at import by mfsgen/depth/zoo.py, each entry checked against
# `ZooEntry` and its spec against the stage's spec dataclass (depth: ModelSpec; inpaint:
# InpaintSpec); adding a model is one entry here.
#
# Every digest was recorded for the same file (same URL, and for Hugging Face the same revision
# where one is pinned) by a project that verifies it on download, or is the Hugging Face LFS object
# id; docs/depth.md says which, per entry. `sha256: null` means no verified digest was found: the
# first download's digest is then recorded and enforced. `non_commercial: true`: the weights'
# licence forbids commercial use. `size_bytes`: the file's size where it is known.
#
# Revisions pinned in URLs: onnx-community/metric3d-vit-small at ee63b95 (its onnx/ folder
# changed); Ruicheng/moge-2-vits-normal-onnx at e50ffda, the revision projects pin with this
# file's digest.

depth:
  # The official runner feeds RGB/255 only; `mfsgen models inspect` shows what the graph does.
  - name: midas_v21_small
    description: "MiDaS v2.1 small (EfficientNet-Lite3): fast, coarse"
    url: "https://github.com/isl-org/MiDaS/releases/download/v2_1/model-small.onnx"
    sha256: "2d8c6cb8f415229daf1eb041024208e2608c9f98e17c81cc7c6ecb449c56fd58"
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/isl-org/MiDaS"
    size_bytes: 66764249
    spec: {output_kind: inverse_depth, normalisation: none, size: {policy: fixed, size: [256, 256]}}

  # ImageNet normalisation is baked into this export: feed RGB/255.
  - name: midas_v21_large
    description: "MiDaS v2.1 large (ResNeXt-101): the paper's default network"
    url: "https://github.com/isl-org/MiDaS/releases/download/v2_1/model-f6b98070.onnx"
    sha256: null
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/isl-org/MiDaS"
    spec: {output_kind: inverse_depth, normalisation: none, size: {policy: fixed, size: [384, 384]}}

  # julienkay's exports put the normalisation inside the graph, (x - 0.5) / 0.5 on RGB/255: feed RGB/255.
  - name: midas_v31_swin2_large
    description: "MiDaS v3.1 DPT Swin2-L 384 (julienkay export)"
    url: "https://github.com/julienkay/com.doji.midas/releases/download/v1.0.0/dpt_swin2_large_384.onnx"
    sha256: null
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/julienkay/com.doji.midas"
    spec: {output_kind: inverse_depth, normalisation: none, input: input_image, output: output_depth, size: {policy: fixed, size: [384, 384]}}

  - name: midas_v31_swin2_tiny
    description: "MiDaS v3.1 DPT Swin2-T 256 (julienkay export): small and fast"
    url: "https://github.com/julienkay/com.doji.midas/releases/download/v1.0.0/dpt_swin2_tiny_256.onnx"
    sha256: null
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/julienkay/com.doji.midas"
    spec: {output_kind: inverse_depth, normalisation: none, input: input_image, output: output_depth, size: {policy: fixed, size: [256, 256]}}

  - name: dpt_large
    description: "MiDaS v3.0 DPT large (ViT-L/16 384, julienkay export)"
    url: "https://github.com/julienkay/com.doji.midas/releases/download/v1.0.0/dpt_large_384.onnx"
    sha256: null
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/julienkay/com.doji.midas"
    spec: {output_kind: inverse_depth, normalisation: none, input: input_image, output: output_depth, size: {policy: fixed, size: [384, 384]}}

  - name: dpt_hybrid
    description: "MiDaS v3 DPT hybrid, community export"
    url: "https://github.com/parkchamchi/MiDaS/releases/download/22.12.07/dpt_hybrid_384.onnx"
    sha256: null
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/parkchamchi/MiDaS"
    spec: {output_kind: inverse_depth, normalisation: half, size: {policy: fixed, size: [384, 384]}}

  - name: depth_anything_v1_small
    description: "Depth Anything V1 small (ViT-S), any size, one image per call"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v1.0.0/depth_anything_vits14.onnx"
    sha256: null
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  # Whether its batch is free is not established (projects using it document [1, 3, H, W]):
  # bind_spec reads it from the graph.
  - name: depth_anything_v2_small
    description: "Depth Anything V2 small (ViT-S), dynamic shape"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vits_dynamic.onnx"
    sha256: "46c4e8eeda3a27f34701831b6a2ec7753d7b38779b215acb5633424703deed8f"
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    size_bytes: 99092268
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  # Input `l_x_`; the output is not named `depth`: take the first one.
  - name: depth_anything_v2_small_static
    description: "Depth Anything V2 small (ViT-S), TorchDynamo export fixed at 518x518"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vits.onnx"
    sha256: "d2b11a11c1d4a12b47608fa65a17ee9a4c605b55ee1730c8e3b526304f2562be"
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    size_bytes: 99373606
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: l_x_, size: {policy: fixed, size: [518, 518]}}

  - name: depth_anything_v2_base
    description: "Depth Anything V2 base (ViT-B), dynamic shape"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vitb_dynamic.onnx"
    sha256: null
    licence: "CC-BY-NC-4.0"
    non_commercial: true
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  - name: depth_anything_v2_large
    description: "Depth Anything V2 large (ViT-L), dynamic shape"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vitl_dynamic.onnx"
    sha256: null
    licence: "CC-BY-NC-4.0"
    non_commercial: true
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  # The metric files: added after the v2.0.0 tag (3128cb9) to the v2.0.0 release with the
  # relative head's final ReLU (zeros, issue #16); PR #27 (cb548af, merged as 9abf814 on
  # 2024-10-03) put the sigmoid back and asked for a re-release. No tag or release follows
  # v2.0.0 and the maintainer pointed to v2.0.0 for the metric files afterwards (issue #29,
  # 2024-10-23), so the corrected files are v2.0.0's assets; the exporter publishes no digests
  # (the indoor one is the digest projects using its metric output pin). docs/depth.md, Zoo.
  - name: depth_anything_v2_small_indoor
    description: "Depth Anything V2 small, metric (Hypersim, up to 20 m)"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vits_indoor_dynamic.onnx"
    sha256: "2e25a3f332b34d885a1b3059cab471f7916a36099325810821b2d6e0471f74ad"
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    spec: {output_kind: metric_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  - name: depth_anything_v2_small_outdoor
    description: "Depth Anything V2 small, metric (Virtual KITTI 2, up to 80 m)"
    url: "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/depth_anything_v2_vits_outdoor_dynamic.onnx"
    sha256: null
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://github.com/fabio-sim/Depth-Anything-ONNX"
    spec: {output_kind: metric_depth, normalisation: imagenet, input: image, output: depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  - name: depth_anything_v2_small_hf
    description: "Depth Anything V2 small (ViT-S), onnx-community export"
    url: "https://huggingface.co/onnx-community/depth-anything-v2-small/resolve/main/onnx/model.onnx"
    sha256: "afb6a5c28f3b6bf1618c6e43f02073ef9dfdc70e937502d51603e57b0a1df10c"
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://huggingface.co/onnx-community/depth-anything-v2-small"
    size_bytes: 99060839
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: pixel_values, output: predicted_depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  - name: depth_anything_v2_base_hf
    description: "Depth Anything V2 base (ViT-B), onnx-community fp16 export"
    url: "https://huggingface.co/onnx-community/depth-anything-v2-base/resolve/main/onnx/model_fp16.onnx"
    sha256: null
    licence: "CC-BY-NC-4.0"
    non_commercial: true
    homepage: "https://huggingface.co/onnx-community/depth-anything-v2-base"
    spec: {output_kind: inverse_depth, normalisation: imagenet, input: pixel_values, output: predicted_depth, size: {policy: multiple, short_side: 518, multiple: 14}}

  # Metric3D: normalised inside the graph (raw 0-255 RGB in); its outputs are metric for a camera
  # with a focal length of 1000 px at the network input's scale (its canonical camera).
  - name: metric3d_v2_small
    description: "Metric3D v2 small (ViT-S), metric depth at focal 1000 px, fp16 export"
    url: "https://huggingface.co/onnx-community/metric3d-vit-small/resolve/ee63b95d92d2f629b3e019e88f57eea7c1e97d4b/onnx/model_fp16.onnx"
    sha256: "4afcc0893dbb3c0c63e270f8bb24bfa63ccf2dc68ab9c0c3601fdae4f0aafd9b"
    licence: "code BSD-2-Clause; the Hugging Face repository declares cc0-1.0; upstream states no licence for the weights"
    non_commercial: false
    homepage: "https://github.com/YvanYin/Metric3D"
    size_bytes: 75778144
    spec: {output_kind: metric_depth, normalisation: raw255, input: pixel_values, output: predicted_depth, focal_px: 1000.0, size: {policy: pad, size: [1064, 616], pad_value: [124, 116, 104]}}

  - name: metric3d_v2_large
    description: "Metric3D v2 large (ViT-L), metric depth at focal 1000 px, fp16 export"
    url: "https://huggingface.co/onnx-community/metric3d-vit-large/resolve/main/onnx/model_fp16.onnx"
    sha256: "bede661725a7e1808f2cd69d07f3d2a6e5b011a1bde4128e5df9d21232224d8e"
    licence: "code BSD-2-Clause; the Hugging Face repository declares cc0-1.0; upstream states no licence for the weights"
    non_commercial: false
    homepage: "https://github.com/YvanYin/Metric3D"
    size_bytes: 825204259
    spec: {output_kind: metric_depth, normalisation: raw255, input: pixel_values, output: predicted_depth, focal_px: 1000.0, size: {policy: pad, size: [1064, 616], pad_value: [124, 116, 104]}}

  # MoGe-2's ONNX graph (microsoft/MoGe docs/onnx.md, commit 0744441): `image` 0-1 RGB (ImageNet
  # normalisation is inside), a constant `num_tokens` (the ViT grid; its example exports with 1800,
  # `infer` defaults to 3600), and `points`, an affine point map whose depth and focal length come
  # from a shift-and-focal fit that `infer` does outside the graph (mfsgen.depth.points), times
  # `metric_scale`; `mask` marks pixels with no point (sky).
  - name: moge2_vits
    description: "MoGe-2 ViT-S (normal), metric point map -> depth and focal length"
    url: "https://huggingface.co/Ruicheng/moge-2-vits-normal-onnx/resolve/e50ffda41565591092adea54c6ac83d6212e1e23/model.onnx"
    sha256: "24eacb5dc7a2c54c7bc98f7de085ffbed79ad006ea5b664c2c2cdc02ff3a52f0"
    licence: "MIT (MoGe; the ONNX repository declares no licence)"
    non_commercial: false
    homepage: "https://github.com/microsoft/MoGe"
    size_bytes: 140852051
    spec: {output_kind: metric_depth, normalisation: none, input: image, output: points, size: {policy: multiple, short_side: 518, multiple: 14}, extra_inputs: {num_tokens: 1800}, points: {mask: mask, scale: metric_scale}}

# Inpainting networks for synthesis' `fill: inpaint_model` (docs/inpaint.md, "Zoo"): an RGB image
# and its hole mask in, the filled image out. Each signature is the exporter's (its export script),
# each digest the Hugging Face LFS object id of the file at the pinned revision, the one projects
# downloading it verify (Carve/LaMa-ONNX at c3c0c9e, lama_fp32.onnx from a3ee2fc;
# andraniksargsyan/migan at 406830d).
inpaint:
  # ExportLama.forward(image, mask): image 0-1, mask 1 = hole, returns clamp(inpainted * 255).
  - name: lama
    description: "Big LaMa (FFC ResNet, Places2), Carve's fp32 export fixed at 512x512"
    url: "https://huggingface.co/Carve/LaMa-ONNX/resolve/c3c0c9e468934d62e79c329e35d82dd09ff8c444/lama_fp32.onnx"
    sha256: "1faef5301d78db7dda502fe59966957ec4b79dd64e16f03ed96913c7a4eb68d6"
    licence: "Apache-2.0"
    non_commercial: false
    homepage: "https://huggingface.co/Carve/LaMa-ONNX"
    size_bytes: 208044816
    spec: {image: image, mask: mask, output: output, normalisation: none, mask_marks: hole, output_range: 0-255, size: {policy: fixed, size: [512, 512]}}

  # scripts/create_onnx_pipeline.py: uint8 `image` and `mask` (255 = known) of any size -> uint8
  # `result`; it finds one bounding box of the holes per call, so one image per call.
  - name: migan
    description: "MI-GAN 512 Places2 ONNX pipeline v2 (crops around the holes, resizes to 512 inside)"
    url: "https://huggingface.co/andraniksargsyan/migan/resolve/406830d0fa60666da0071c342ad2fbc8f30c5c64/migan_pipeline_v2.onnx"
    sha256: "6f1f3530a1a2324b19752018ce756088b07973cda8d7d890034ace5c8a48c40b"
    licence: "MIT"
    non_commercial: false
    homepage: "https://github.com/Picsart-AI-Research/MI-GAN"
    size_bytes: 28079181
    spec: {image: image, mask: mask, output: result, normalisation: raw255, mask_marks: known, size: {policy: multiple, multiple: 1}, max_batch: 1}
