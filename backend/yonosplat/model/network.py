"""The YoNoSplat network: images (+ optional intrinsics) -> per-view local Gaussians,
camera poses and focal lengths, in one forward pass.

    images --DINOv2--> tokens --(+ICE)--> alternating frame/global decoder
        --> centre head      -> per-pixel (x, y, log z) -> local point (x z, y z, z)
        --> Gaussian head    -> per-pixel opacity, scale, rotation, SH   (+ RGB skip)
        --> camera head      -> per-view c2w, relative to view 0
    encoder CLS --> intrinsic head -> per-view (fx/W, fy/H)
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.geometry import invert_rigid
from ..errors import InputError
from .config import ModelConfig
from .encoder import DinoEncoder
from .heads import CameraHead, PixelHead, TokenDecoder
from .ice import intrinsic_embedding
from .layers import Block, Mlp, PatchEmbed, RoPE2D, RotaryPositions, grid_positions, with_special_positions

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class NetworkOutput:
    """Per-view predictions; HW = pixels per view (one Gaussian per input pixel)."""

    local_means: Tensor  # (B, V, HW, 3) camera frame, OpenCV axes
    scales: Tensor  # (B, V, HW, 3)
    rotations: Tensor  # (B, V, HW, 4) wxyz, camera frame
    opacities: Tensor  # (B, V, HW)
    sh: Tensor  # (B, V, HW, K, 3)
    c2w: Tensor  # (B, V, 4, 4) predicted, relative to view 0
    focal: Tensor  # (B, V, 2) predicted normalised (fx/W, fy/H)
    intrinsics_used: Tensor  # (B, V, 3, 3) normalised K that conditioned ICE
    image_size: tuple[int, int]  # (H, W)


class Backbone(nn.Module):
    """Encoder, intrinsic head, ICE and the alternating frame/global decoder."""

    def __init__(self, cfg: ModelConfig, rope: RoPE2D):
        super().__init__()
        dim = cfg.embed_dim
        self.cfg = cfg
        self.encoder = DinoEncoder(cfg)
        self.intrinsic_head = Mlp(dim, dim, 2)
        self.decoder = nn.ModuleList(
            Block(dim, cfg.decoder_heads, cfg.mlp_ratio, layer_scale=0.01, qk_norm=True, rope=rope)
            for _ in range(cfg.decoder_depth)
        )
        self.register_token = nn.Parameter(torch.randn(1, 1, cfg.decoder_registers, dim) * 1e-6)
        self.intrinsics_embed_layer = PatchEmbed(cfg.patch_size, (cfg.ice_degree + 1) ** 2, dim, norm=True)
        nn.init.zeros_(self.intrinsics_embed_layer.proj.weight)  # ICE starts as a no-op
        nn.init.zeros_(self.intrinsics_embed_layer.proj.bias)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.gradient_checkpointing = False

    def forward(self, images: Tensor, K_norm: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """images (B, V, 3, H, W) in [0, 1] -> (tokens (B*V, R+hw, 2*dim), positions, focal (B, V, 2), K used)."""
        b, v, _, h, w = images.shape
        flat = ((images - self.image_mean) / self.image_std).reshape(b * v, 3, h, w)
        cls, patches = self.encoder(flat)
        focal = F.relu(self.intrinsic_head(cls)).float().reshape(b, v, 2)
        if K_norm is None:  # uncalibrated: the predicted focal with a centred principal point
            K_norm = normalized_K_from_focal(focal)
        ice = intrinsic_embedding(K_norm.reshape(b * v, 3, 3), h, w, self.cfg.ice_degree)
        tokens = patches + self.intrinsics_embed_layer(ice.to(patches.dtype))
        tokens, positions = self.decode(tokens, b, v, h // self.cfg.patch_size, w // self.cfg.patch_size)
        return tokens, positions, focal, K_norm

    def decode(self, tokens: Tensor, b: int, v: int, rows: int, cols: int) -> tuple[Tensor, Tensor]:
        registers = self.register_token.expand(b * v, -1, -1, -1).reshape(b * v, -1, tokens.shape[-1])
        x = torch.cat([registers, tokens], dim=1)
        n = x.shape[1]
        pos = RotaryPositions(with_special_positions(grid_positions(b * v, rows, cols, x.device, offset=1),
                                                     registers.shape[1]))
        pos_global = pos.reshape(b, v * n)
        last_two = []
        for i, block in enumerate(self.decoder):
            if i % 2 == 0:  # frame attention: tokens of one view
                x = self._run(block, x.reshape(b * v, n, -1), pos)
            else:  # global attention: tokens of all views of a scene
                x = self._run(block, x.reshape(b, v * n, -1), pos_global)
            if i >= len(self.decoder) - 2:
                last_two.append(x.reshape(b * v, n, -1))
        return torch.cat(last_two, dim=-1), pos

    def _run(self, block: nn.Module, x: Tensor, pos: RotaryPositions) -> Tensor:
        if self.gradient_checkpointing and self.training:
            return torch.utils.checkpoint.checkpoint(block, x, pos, use_reentrant=False)
        return block(x, pos)


class YoNoSplat(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        rope = RoPE2D(cfg.rope_frequency)
        token_dim = 2 * cfg.embed_dim  # the decoder's last two blocks, concatenated
        head = dict(dim=cfg.head_dim, depth=cfg.head_depth, heads=cfg.head_heads, mlp_ratio=cfg.mlp_ratio, rope=rope)
        self.backbone = Backbone(cfg, rope)
        self.point_decoder = TokenDecoder(token_dim, out_dim=cfg.head_dim, **head)
        self.point_head = PixelHead(cfg.head_dim, 3, cfg.head_patch_size)
        self.gaussian_decoder = TokenDecoder(token_dim, out_dim=cfg.head_dim, **head)
        self.gaussian_head = PixelHead(cfg.head_dim, cfg.gaussian_channels, cfg.head_patch_size)
        self.camera_decoder = TokenDecoder(token_dim, out_dim=cfg.camera_dim, **head)
        self.camera_head = CameraHead(cfg.camera_dim)
        self.rgb_embed = PatchEmbed(cfg.head_patch_size, 3, token_dim, norm=True)
        nn.init.zeros_(self.rgb_embed.proj.weight)  # the RGB skip starts as a no-op
        nn.init.zeros_(self.rgb_embed.proj.bias)

    # -- training helpers -------------------------------------------------------------
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """'pretrained' (encoder and decoder, from Pi3) and 'heads' (everything else)."""
        pretrained = [p for n, p in self.named_parameters() if n.startswith(("backbone.encoder.", "backbone.decoder."))]
        ids = {id(p) for p in pretrained}
        return {"pretrained": pretrained, "heads": [p for p in self.parameters() if id(p) not in ids]}

    def parameters_unused_by_geometry(self, with_depth: bool) -> list[nn.Parameter]:
        """What no geometric loss (pose, intrinsics, point map) reaches: the Gaussian-parameter
        branch and the RGB skip, and the centre branch too when there is no point-map loss."""
        modules = [self.gaussian_decoder, self.gaussian_head, self.rgb_embed]
        if not with_depth:
            modules += [self.point_decoder, self.point_head]
        return [p for module in modules for p in module.parameters()]

    # -- reduced-precision inference -----------------------------------------------------
    def transformer_matmul_modules(self) -> list[nn.Module]:
        """The Linear and Conv2d layers of the transformers (encoder, decoder, head decoders,
        RGB skip): the bulk of the weights and of the work. The intrinsic, pixel and camera
        output layers are not among them; they always run in float32."""
        roots = [self.backbone.encoder, self.backbone.decoder, self.backbone.intrinsics_embed_layer,
                 self.point_decoder, self.gaussian_decoder, self.camera_decoder, self.rgb_embed]
        return [m for root in roots for m in root.modules() if isinstance(m, (nn.Linear, nn.Conv2d))]

    def store_matmul_weights(self, dtype: torch.dtype) -> "YoNoSplat":
        """Keep the transformers' Linear/Conv weights in ``dtype`` (torch.bfloat16 for fast
        inference): half the memory, and autocast does not convert about a gigabyte of
        weights on every forward pass. LayerNorms, LayerScales and output layers stay float32,
        so the residual stream and the outputs keep full precision. Such a model runs only
        under autocast of that dtype; `forward` turns it on by itself."""
        for module in self.transformer_matmul_modules():
            module.to(dtype)
        return self

    @property
    def matmul_dtype(self) -> torch.dtype:
        return self.backbone.encoder.patch_embed.proj.weight.dtype

    def inference_dtype(self, requested: torch.dtype | None) -> torch.dtype | None:
        """The autocast dtype a forward pass runs in (None: float32): the requested one, except
        that a model storing reduced-precision weights runs in that precision and no other."""
        if self.matmul_dtype == torch.float32:
            return requested
        if requested not in (None, self.matmul_dtype):
            raise InputError(f"this model stores its weights in {self.matmul_dtype} and cannot run in {requested}; "
                             "load it again with dtype='fp32'")
        return self.matmul_dtype

    def set_gradient_checkpointing(self, enabled: bool = True) -> None:
        for module in self.modules():
            if hasattr(module, "gradient_checkpointing"):
                module.gradient_checkpointing = enabled

    # -- inference --------------------------------------------------------------------
    def forward(
        self,
        images: Tensor,
        intrinsics: Tensor | None = None,
        autocast_dtype: torch.dtype | None = None,
        head_chunk: int | None = None,
    ) -> NetworkOutput:
        """images (B, V, 3, H, W) in [0, 1]; intrinsics (B, V, 3, 3) normalised K or None.

        `autocast_dtype` (e.g. torch.bfloat16) runs the transformer in reduced precision;
        the output projections stay in float32. `head_chunk` bounds how many views the
        per-view heads process at once (memory grows linearly with the view count).
        """
        b, v, _, h, w = images.shape
        p = self.cfg.patch_size
        autocast_dtype = self.inference_dtype(autocast_dtype)
        if h % p or w % p:
            raise ValueError(f"image size {w}x{h} is not a multiple of the patch size {p}")
        rows, cols = h // p, w // p
        r = self.cfg.decoder_registers
        with self._autocast(images.device, autocast_dtype):
            tokens, positions, focal, K_used = self.backbone(images, intrinsics)
            camera_tokens = self.camera_decoder(tokens, positions)[:, r:]
        with torch.autocast(device_type=images.device.type, enabled=False):
            c2w = self.camera_head(camera_tokens.float()).reshape(b, v, 4, 4)
        c2w = invert_rigid(c2w[:, :1]) @ c2w  # relative to the first view

        chunk = head_chunk or b * v
        centres, params = [], []
        for start in range(0, b * v, chunk):
            sl = slice(start, start + chunk)
            c, g = self._pixel_heads(tokens[sl], images.reshape(b * v, 3, h, w)[sl], rows, cols, autocast_dtype)
            centres.append(c)
            params.append(g)
        centres = torch.cat(centres).reshape(b, v, h * w, 3)
        params = torch.cat(params).reshape(b, v, h * w, -1)
        return self._activate(centres, params, c2w, focal, K_used, (h, w))

    def _pixel_heads(self, tokens, images, rows, cols, autocast_dtype):
        r, up = self.cfg.decoder_registers, self.cfg.upsample
        with self._autocast(images.device, autocast_dtype):
            special, patches = tokens[:, :r], tokens[:, r:]
            grid = patches.transpose(1, 2).reshape(patches.shape[0], -1, rows, cols)
            grid = F.interpolate(grid, scale_factor=up, mode="bilinear", align_corners=False)
            patches = grid.flatten(2).transpose(1, 2)
            pos = RotaryPositions(with_special_positions(grid_positions(len(tokens), rows * up, cols * up,
                                                                        tokens.device, 1), r))
            point_tokens = torch.cat([special, patches], dim=1)
            gaussian_tokens = torch.cat([special, patches + self.rgb_embed(images)], dim=1)
            point_hidden = self.point_decoder(point_tokens, pos)[:, r:]
            gaussian_hidden = self.gaussian_decoder(gaussian_tokens, pos)[:, r:]
        with torch.autocast(device_type=images.device.type, enabled=False):
            centres = self.point_head(point_hidden.float(), rows * up, cols * up)
            params = self.gaussian_head(gaussian_hidden.float(), rows * up, cols * up)
        return centres, params

    def _activate(self, centres, params, c2w, focal, K_used, size) -> NetworkOutput:
        cfg = self.cfg
        xy, log_z = centres.split([2, 1], dim=-1)
        z = log_z.exp()
        local = torch.cat([xy * z, z], dim=-1)
        opacity_logit, raw_scale, raw_quat, raw_sh = params.split([1, 3, 4, 3 * cfg.num_sh], dim=-1)
        scales = (cfg.scale_multiplier * F.softplus(raw_scale)).clamp_max(cfg.scale_max)
        # The released heads emit quaternions as (x, y, z, w); reorder to wxyz.
        quat_xyzw = raw_quat / (raw_quat.norm(dim=-1, keepdim=True) + 1e-8)
        rotations = torch.cat([quat_xyzw[..., 3:], quat_xyzw[..., :3]], dim=-1)
        sh = raw_sh.reshape(*raw_sh.shape[:-1], 3, cfg.num_sh).transpose(-1, -2)  # channel-major -> (K, 3)
        sh = sh * _sh_band_damping(cfg.sh_degree, sh.device)[:, None]
        return NetworkOutput(
            local_means=local,
            scales=scales,
            rotations=rotations,
            opacities=opacity_logit[..., 0].sigmoid(),
            sh=sh,
            c2w=c2w,
            focal=focal,
            intrinsics_used=K_used,
            image_size=size,
        )

    @staticmethod
    def _autocast(device: torch.device, dtype: torch.dtype | None):
        if dtype is None or dtype == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=dtype)


def normalized_K_from_focal(focal: Tensor) -> Tensor:
    """(..., 2) normalised focal lengths -> (..., 3, 3) normalised K with the principal point at the centre.

    The focal is floored at 1e-3 so an untrained head cannot make K singular."""
    fx, fy = focal.clamp_min(1e-3).unbind(-1)
    zero, half, one = torch.zeros_like(fx), torch.full_like(fx, 0.5), torch.ones_like(fx)
    rows = [torch.stack([fx, zero, half], -1), torch.stack([zero, fy, half], -1), torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, dim=-2)


def _sh_band_damping(degree: int, device) -> Tensor:
    """Higher SH bands start small (0.1 * 0.25^l) so early training is view-independent."""
    weights = torch.ones((degree + 1) ** 2, device=device)
    for band in range(1, degree + 1):
        weights[band * band : (band + 1) ** 2] = 0.1 * 0.25**band
    return weights
