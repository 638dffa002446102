"""Fast procedural training scenes, rendered by analytic ray casting in torch.

Blender (`yonosplat make-data`) makes the richer scenes, but path-traced frames are slow
on a CPU (benchmarks/results/datagen_speed.json). This engine makes scenes of the same
kind -- a textured room with textured boxes and spheres inside, lit by a point light, seen
along walk-through and orbit camera paths -- by analytic ray casting, cheap enough that a
small model can be trained on a CPU (the bundled model's card says how it was). Everything
is seeded: the same seed gives the same scenes and cameras.

World axes are y-up; cameras are OpenCV camera-to-world (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core import geometry

TEXTURE_SIZE = 128


@dataclass
class Surface:
    texture: torch.Tensor  # (3, T, T) in [0, 1]
    tiles: float  # texture repeats per metre


@dataclass
class Scene:
    room: np.ndarray  # (3,) half extents of the room box
    room_surfaces: list[Surface]  # 6 walls: -x, +x, -y, +y, -z, +z
    box_centres: np.ndarray  # (B, 3)
    box_half: np.ndarray  # (B, 3)
    box_yaw: np.ndarray  # (B,) rotation about the world y axis
    box_surfaces: list[Surface]
    sphere_centres: np.ndarray  # (S, 3)
    sphere_radii: np.ndarray  # (S,)
    sphere_surfaces: list[Surface]
    light: np.ndarray  # (3,) point light position
    ambient: float


# -- textures ---------------------------------------------------------------------------

def _random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    hue = rng.uniform(0, 1) + np.linspace(0, rng.uniform(0.15, 0.6), n)
    sat, val = rng.uniform(0.3, 0.9, n), rng.uniform(0.35, 0.95, n)
    # HSV -> RGB
    h6 = (hue % 1.0) * 6
    c = val * sat
    x = c * (1 - np.abs(h6 % 2 - 1))
    rgb = np.zeros((n, 3))
    for i, (lo, order) in enumerate([(0, (c, x, 0)), (1, (x, c, 0)), (2, (0, c, x)), (3, (0, x, c)), (4, (x, 0, c)), (5, (c, 0, x))]):
        mask = (h6 >= lo) & (h6 < lo + 1)
        for ch in range(3):
            val_ch = order[ch]
            rgb[mask, ch] = (val_ch[mask] if isinstance(val_ch, np.ndarray) else val_ch)
    return rgb + (val - c)[:, None]


def random_texture(rng: np.random.Generator) -> torch.Tensor:
    """A tileable procedural texture: stripes/plaid, checkers, value noise or blobs, coloured."""
    t = TEXTURE_SIZE
    u, v = np.meshgrid(np.arange(t) / t, np.arange(t) / t, indexing="xy")
    kind = rng.integers(4)
    if kind == 0:  # sums of integer-frequency waves (tileable)
        field = sum(np.sin(2 * np.pi * (rng.integers(1, 6) * u + rng.integers(-5, 6) * v) + rng.uniform(0, 6.3))
                    for _ in range(rng.integers(2, 5)))
    elif kind == 1:  # checkers
        n = rng.integers(2, 9)
        field = ((np.floor(u * n) + np.floor(v * n)) % 2) * 2 - 1 + 0.3 * np.sin(2 * np.pi * 3 * u)
    else:  # value noise at one or two octaves (bilinear, wraps around)
        field = np.zeros((t, t))
        for octave in range(rng.integers(1, 3) + kind - 2):
            cells = int(rng.integers(3, 9)) * (2**octave)
            grid = torch.from_numpy(rng.uniform(-1, 1, (1, 1, cells, cells)))
            grid = torch.cat([grid, grid[..., :1, :]], dim=2)
            grid = torch.cat([grid, grid[..., :, :1]], dim=3)
            up = F.interpolate(grid, size=(t + t // cells, t + t // cells), mode="bicubic", align_corners=True)
            field = field + up[0, 0, :t, :t].numpy() / (octave + 1)
    field = (field - field.min()) / max(float(np.ptp(field)), 1e-6)
    colours = _random_colours(rng, 3)
    ramp = np.stack([np.interp(field, [0, 0.5, 1], colours[:, ch]) for ch in range(3)])
    ramp *= rng.uniform(0.85, 1.0, (t, t))[None]  # fine grain: gives every surface texture to match
    return torch.from_numpy(np.clip(ramp, 0, 1)).float()


def _surface(rng) -> Surface:
    return Surface(random_texture(rng), float(rng.uniform(0.25, 0.8)))


# -- scenes and cameras -------------------------------------------------------------------

def random_scene(rng: np.random.Generator) -> Scene:
    room = rng.uniform([3.0, 1.6, 3.0], [5.5, 2.6, 5.5])
    boxes = int(rng.integers(2, 6))
    spheres = int(rng.integers(1, 4))
    box_half = rng.uniform(0.2, 0.6, (boxes, 3))
    angle = rng.uniform(0, 2 * np.pi, boxes)
    radius = rng.uniform(0.0, 1.3, boxes)
    box_centres = np.stack([radius * np.cos(angle), -room[1] + box_half[:, 1] + rng.uniform(0, 0.8, boxes),
                            radius * np.sin(angle)], -1)
    s_angle, s_rad = rng.uniform(0, 2 * np.pi, spheres), rng.uniform(0.0, 1.3, spheres)
    sphere_radii = rng.uniform(0.2, 0.55, spheres)
    sphere_centres = np.stack([s_rad * np.cos(s_angle), rng.uniform(-room[1] + 0.3, 0.8, spheres),
                               s_rad * np.sin(s_angle)], -1)
    light = np.array([rng.uniform(-1.5, 1.5), room[1] - 0.3, rng.uniform(-1.5, 1.5)])
    return Scene(room, [_surface(rng) for _ in range(6)], box_centres, box_half, rng.uniform(0, np.pi, boxes),
                 [_surface(rng) for _ in range(boxes)], sphere_centres, sphere_radii,
                 [_surface(rng) for _ in range(spheres)], light, float(rng.uniform(0.25, 0.45)))


Y_UP = np.array([0.0, 1.0, 0.0])  # the rooms' up axis: cameras look at targets with it up in the picture


def camera_path(scene: Scene, rng: np.random.Generator, frames: int) -> np.ndarray:
    """(frames, 4, 4) poses: a walk-through (like RE10K) or an orbit (like DL3DV)."""
    height = rng.uniform(-0.6, 0.6)
    if rng.uniform() < 0.5:  # orbit around the middle of the room
        radius = rng.uniform(2.2, min(scene.room[0], scene.room[2]) - 0.5)
        start, sweep = rng.uniform(0, 2 * np.pi), rng.uniform(0.6, 2.0) * rng.choice([-1, 1])
        target = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.8, 0.0), rng.uniform(-0.4, 0.4)])
        angles = start + sweep * np.linspace(0, 1, frames)
        eyes = np.stack([radius * np.cos(angles), np.full(frames, height), radius * np.sin(angles)], -1)
        targets = np.repeat(target[None], frames, 0)
    else:  # walk along a line at the edge of the room, looking across it
        angle = rng.uniform(0, 2 * np.pi)
        side = np.array([np.cos(angle), 0.0, np.sin(angle)])
        along = np.array([-side[2], 0.0, side[0]])
        dist = rng.uniform(2.2, min(scene.room[0], scene.room[2]) - 0.5)
        length = rng.uniform(1.0, 2.5)
        steps = np.linspace(-0.5, 0.5, frames) * length
        eyes = dist * side + steps[:, None] * along + np.array([0.0, height, 0.0])
        look = -side + rng.uniform(-0.4, 0.4) * along
        pan = rng.uniform(-0.3, 0.3) * np.linspace(-1, 1, frames)
        targets = eyes + 3.0 * (look + pan[:, None] * along) + np.array([0.0, rng.uniform(-0.5, 0.2), 0.0])
    jitter = rng.normal(0, 0.01, eyes.shape)
    return np.stack([geometry.look_at(e + j, t, Y_UP) for e, j, t in zip(eyes, jitter, targets)])


def random_intrinsics(rng: np.random.Generator) -> np.ndarray:
    """Normalised K with a horizontal field of view between 50 and 80 degrees."""
    fov = np.deg2rad(rng.uniform(50, 80))
    f = 0.5 / np.tan(fov / 2)
    return np.array([[f, 0, 0.5 + rng.uniform(-0.02, 0.02)], [0, f, 0.5 + rng.uniform(-0.02, 0.02)], [0, 0, 1.0]])


# -- ray casting --------------------------------------------------------------------------

def _sample(surface: Surface, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    grid = torch.stack([(u * surface.tiles) % 1.0, (v * surface.tiles) % 1.0], -1) * 2 - 1
    return F.grid_sample(surface.texture[None], grid[None, None], mode="bilinear", align_corners=False)[0, :, 0].T


def raycast(scene: Scene, c2w: np.ndarray, K_norm: np.ndarray, width: int, height: int, supersample: int = 1,
            return_hits: bool = False, return_depth: bool = False):
    """uint8 (H, W, 3) image of the scene from one camera. With `return_hits` also the
    (H*W*s*s, 3) world points that the (supersampled) pixel rays hit; with `return_depth`
    also the (H, W) float32 z-depth of each pixel in the camera frame (the mean over its
    supersamples). Extra outputs follow the image in that order."""
    w, h = width * supersample, height * supersample
    pose = torch.from_numpy(c2w).float()
    origin, dirs = _camera_rays(pose, K_norm, w, h)
    nearest = _NearestHit(dirs.shape[0])
    _hit_room(scene, origin, dirs, nearest)
    _hit_boxes(scene, origin, dirs, nearest)
    _hit_spheres(scene, origin, dirs, nearest)
    points = origin + nearest.t[:, None] * dirs
    image = _shade_hits(scene, points, nearest, h, w)
    image = F.avg_pool2d(image[None], supersample)[0].permute(1, 2, 0)
    pixels = (image.numpy() * 255 + 0.5).astype(np.uint8)
    extras = []
    if return_hits:
        extras.append(points.numpy())
    if return_depth:
        # z = t * (unit ray . camera forward axis): the depth convention of a pinhole camera.
        z = (nearest.t * (dirs @ pose[:3, 2])).reshape(1, 1, h, w)
        extras.append(F.avg_pool2d(z, supersample)[0, 0].numpy())
    return (pixels, *extras) if extras else pixels


def _camera_rays(pose: torch.Tensor, K_norm: np.ndarray, w: int, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(origins, unit world directions), (w*h, 3) each, of the rays through the pixel centres, row-major."""
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    K = torch.from_numpy(K_norm).float()
    dirs_cam = torch.stack([(xx - K[0, 2]) / K[0, 0], (yy - K[1, 2]) / K[1, 1], torch.ones_like(xx)], -1).reshape(-1, 3)
    dirs = dirs_cam @ pose[:3, :3].T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    return pose[:3, 3].expand_as(dirs), dirs


class _NearestHit:
    """Per ray, the nearest hit so far: its distance ``t`` (inf: none yet), surface normal and colour."""

    def __init__(self, n: int):
        self.t = torch.full((n,), float("inf"), dtype=torch.float32)
        self.normal = torch.zeros(n, 3, dtype=torch.float32)
        self.colour = torch.zeros(n, 3, dtype=torch.float32)

    def take(self, t: torch.Tensor, hit_normal: torch.Tensor, hit_colour_fn) -> None:
        """Keep the hits at ``t`` nearer than the nearest so far; ``hit_colour_fn(mask)`` colours those rays."""
        closer = torch.isfinite(t) & (t > 1e-4) & (t < self.t)
        if bool(closer.any()):
            self.t[closer] = t[closer]
            self.normal[closer] = hit_normal[closer]
            self.colour[closer] = hit_colour_fn(closer).float()


def _hit_room(scene: Scene, origin: torch.Tensor, dirs: torch.Tensor, nearest: _NearestHit) -> None:
    """Room interior: the exit point through the nearest wall."""
    n = dirs.shape[0]
    room = torch.from_numpy(scene.room).float()
    sign = torch.where(dirs > 0, 1.0, -1.0).float()
    # A ray parallel to a wall pair never meets it: +inf, so that min() picks another wall
    # (dividing by a tiny stand-in gave a huge negative t that won the min and left the
    # pixel without a hit: a NaN colour).
    parallel = dirs.abs() <= 1e-12
    t_axes = torch.where(parallel, float("inf"), (sign * room - origin) / dirs.where(~parallel, torch.ones_like(dirs)))
    t_room, axis = t_axes.min(dim=-1)
    hit = origin + t_room[:, None] * dirs
    wall = axis * 2 + (sign.gather(1, axis[:, None])[:, 0] > 0).long()
    wall_normal = torch.zeros(n, 3, dtype=torch.float32)
    wall_normal.scatter_(1, axis[:, None], -sign.gather(1, axis[:, None]))
    uv_axes = torch.tensor([[1, 2], [0, 2], [0, 1]])[axis]

    def wall_colour(mask):
        out = torch.zeros(int(mask.sum()), 3)
        points, idx, walls = hit[mask].float(), uv_axes[mask], wall[mask]
        u, v = points.gather(1, idx[:, :1])[:, 0], points.gather(1, idx[:, 1:])[:, 0]
        for k in range(6):
            sel = walls == k
            if bool(sel.any()):
                out[sel] = _sample(scene.room_surfaces[k], u[sel], v[sel])
        return out

    nearest.take(t_room, wall_normal, wall_colour)


def _hit_boxes(scene: Scene, origin: torch.Tensor, dirs: torch.Tensor, nearest: _NearestHit) -> None:
    """Boxes, rotated about y: slab test in box coordinates."""
    n = dirs.shape[0]
    for b in range(len(scene.box_half)):
        c, s = math.cos(scene.box_yaw[b]), math.sin(scene.box_yaw[b])
        rot = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float32)  # box -> world
        o = (origin - torch.from_numpy(scene.box_centres[b]).float()) @ rot
        d = dirs @ rot
        half = torch.from_numpy(scene.box_half[b]).float()
        d_safe = d.where(d.abs() > 1e-12, torch.full_like(d, 1e-12))
        t1, t2 = (-half - o) / d_safe, (half - o) / d_safe
        t_near, near_axis = torch.minimum(t1, t2).max(dim=-1)
        t_far = torch.maximum(t1, t2).min(dim=-1).values
        t_hit = torch.where((t_near <= t_far) & (t_near > 0), t_near, torch.full_like(t_near, float("inf")))
        local_normal = torch.zeros(n, 3, dtype=torch.float32)
        local_normal.scatter_(1, near_axis[:, None], -torch.sign(d.gather(1, near_axis[:, None])))
        local_hit = o + t_near[:, None] * d
        face_uv = torch.tensor([[1, 2], [0, 2], [0, 1]])[near_axis]

        def box_colour(mask, local_hit=local_hit, face_uv=face_uv, b=b):
            p, idx = local_hit[mask].float(), face_uv[mask]
            return _sample(scene.box_surfaces[b], p.gather(1, idx[:, :1])[:, 0], p.gather(1, idx[:, 1:])[:, 0])

        nearest.take(t_hit, local_normal @ rot.T, box_colour)


def _hit_spheres(scene: Scene, origin: torch.Tensor, dirs: torch.Tensor, nearest: _NearestHit) -> None:
    """Spheres: the nearer root of the ray-sphere quadratic, in front of the camera."""
    for k in range(len(scene.sphere_radii)):
        centre = torch.from_numpy(scene.sphere_centres[k]).float()
        oc = origin - centre
        b_half = (oc * dirs).sum(-1)
        disc = b_half**2 - ((oc * oc).sum(-1) - scene.sphere_radii[k] ** 2)
        t_hit = -b_half - disc.clamp_min(0).sqrt()
        t_hit = torch.where((disc > 0) & (t_hit > 0), t_hit, torch.full_like(t_hit, float("inf")))
        points = origin + t_hit.clamp(max=1e6)[:, None] * dirs
        sphere_normal = (points - centre) / scene.sphere_radii[k]

        def sphere_colour(mask, sphere_normal=sphere_normal, k=k):
            nrm = sphere_normal[mask].float()
            u = torch.atan2(nrm[:, 2], nrm[:, 0]) / (2 * math.pi) * 4 * scene.sphere_radii[k]
            v = torch.acos(nrm[:, 1].clamp(-1, 1)) / math.pi * 2 * scene.sphere_radii[k]
            return _sample(scene.sphere_surfaces[k], u, v)

        nearest.take(t_hit, sphere_normal, sphere_colour)


def _shade_hits(scene: Scene, points: torch.Tensor, nearest: _NearestHit, h: int, w: int) -> torch.Tensor:
    """(3, h, w) colours in [0, 1] of the hit points under the point light: ambient plus Lambert
    with distance falloff."""
    to_light = torch.from_numpy(scene.light).float() - points
    dist = to_light.norm(dim=-1, keepdim=True)
    lambert = ((nearest.normal * to_light / dist).sum(-1)).abs().clamp(0, 1)  # walls face inwards either way
    falloff = 1.0 / (1.0 + 0.04 * dist[:, 0] ** 2)
    shade = scene.ambient + (1 - scene.ambient) * lambert * falloff * 1.3
    return (nearest.colour * shade[:, None]).clamp(0, 1).reshape(h, w, 3).permute(2, 0, 1)


# -- datasets -----------------------------------------------------------------------------

def make_scene_example(index: int, seed: int, frames: int, width: int, height: int) -> dict:
    """One RE10K-style scene dict (see yonosplat.data.re10k.make_example)."""
    from .re10k import make_example

    rng = np.random.default_rng([seed, index])
    scene = random_scene(rng)
    poses = camera_path(scene, rng, frames)
    K = random_intrinsics(rng)
    images, depths = zip(*(raycast(scene, pose, K, width, height, return_depth=True) for pose in poses))
    return make_example(f"procedural_{seed}_{index:05d}", images, poses, np.repeat(K[None], frames, 0), fmt="png",
                        depths=np.stack(depths))


def _one_thread() -> None:
    torch.set_num_threads(1)  # a worker process renders one scene at a time on one core


def _examples(indices: list[int], seed: int, frames: int, width: int, height: int, workers: int):
    """make_scene_example for each index, in order; ``workers`` > 1 renders them in that many
    processes (a scene depends only on (seed, index), so the examples are the same)."""
    if workers <= 1:
        yield from (make_scene_example(i, seed, frames, width, height) for i in indices)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from itertools import repeat

    # spawn, not fork: a forked child of a process whose OpenMP pool has run can hang.
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_one_thread)
    try:
        yield from pool.map(make_scene_example, indices, repeat(seed), repeat(frames), repeat(width), repeat(height))
    finally:  # on an error or Ctrl-C, scenes not yet started are dropped, not rendered
        pool.shutdown(wait=True, cancel_futures=True)


def write_procedural_dataset(out: str | Path, scenes: int, frames: int = 24, size: tuple[int, int] = (112, 112),
                             seed: int = 0, test_fraction: float = 0.1, chunk_size: int = 16,
                             progress=None, workers: int = 1) -> dict[str, int]:
    """Write `scenes` procedural scenes as RE10K chunks under out/train and out/test (the
    first round(scenes * test_fraction) indices are the test split). ``workers`` > 1 renders
    scenes in that many processes; the files are the same as with one."""
    from .re10k import write_chunk, write_index

    out = Path(out)
    width, height = size
    test_count = int(round(scenes * test_fraction))
    splits = (("test", list(range(test_count))), ("train", list(range(test_count, scenes))))
    examples = _examples(list(range(scenes)), seed, frames, width, height, workers)
    counts = {}
    try:
        for split, indices in splits:
            folder = out / split
            folder.mkdir(parents=True, exist_ok=True)
            index, batch, chunk_id = {}, [], 0
            for i in indices:
                batch.append(next(examples))
                if progress:
                    progress(f"{split} scene {i}", (i + 1) / scenes)
                if len(batch) == chunk_size or i == indices[-1]:
                    name = f"{chunk_id:06d}.torch"
                    write_chunk(folder / name, batch)
                    index.update({ex["key"]: name for ex in batch})
                    batch, chunk_id = [], chunk_id + 1
            write_index(folder, index)
            counts[split] = len(indices)
    finally:
        examples.close()
    return counts
