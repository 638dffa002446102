"""Evaluation as in the paper, one module per concern:

- metrics: PSNR and SSIM (scikit-image's definition), batched in torch;
- lpips: LPIPS with our VGG16 trunk and the lpips package's linear heads;
- pose: relative-pose errors and AUC (NoPoSplat and VGGT protocols);
- refine: target-pose alignment, post-optimisation, `refine_reconstruction` for users;
- runner: the `yonosplat eval` loop over RE10K chunks -> metrics.json;
- table: the paper-style table.md.
"""
