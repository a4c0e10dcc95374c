"""How far cachekit's PIL frame preprocessing is from OpenVLA-OFT's TensorFlow evaluation path.

    PYTHONPATH=$PWD /tmp/tfvenv/bin/python tools/tf_vs_pil.py [--toy 6] [--synthetic 6] [--json OUT]

TensorFlow is an optional extra for this script only: it is not in the lock and cachekit never imports
it. docs/guide.md ("Where cachekit's frames differ from upstream's TensorFlow ops") says how to make a
scratch environment that has it next to cachekit's locked dependencies, and records the numbers.

Upstream (``experiments/robot/openvla_utils.py`` of moojink/openvla-oft, as its LIBERO eval runs it):
``resize_image_for_policy`` (``tf.image.encode_jpeg`` at its default quality 95, ``tf.io.decode_image``,
``tf.image.resize(..., "lanczos3", antialias=True)``, round, clip, uint8), then ``center_crop_image``
(``convert_image_dtype`` to float, ``tf.image.crop_and_resize`` of the centred box of 0.9 area back to
224, ``convert_image_dtype`` back to uint8). Those few TF ops are written out below, as upstream calls them.

cachekit's side is its own code, imported: ``PrismaticTeacher.prepare_image`` of the ``oft-7b``
preset (the config ``load_openvla_oft`` resolves for a published checkpoint: 224 px, PIL Lanczos,
0.9-area centre crop), with and without ``--jpeg-quality 95``, and ``collate`` for the model's
per-tower normalization. Frames are 256x256 like LIBERO's agentview: the toy renderer
(``cachekit.toy.ToyEnv``: flat colours, hard edges) and synthetic ones (smooth gradients with
Gaussian noise; low-frequency texture with sharp-edged boxes and mild noise, closer to a render).

Printed per comparison, over every channel value of every frame: max and mean |difference| in uint8
levels, the share of values that differ, that differ by more than 2 levels, and of pixels with any
channel differing; then the largest and mean |difference| after each tower's normalization (in units of
its std). One more row decodes TF's JPEG with ``INTEGER_ACCURATE``: it locates the JPEG difference in the
decoder's IDCT (``decode_image`` uses libjpeg's fast integer IDCT, PIL the accurate one).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SIZE, LIBERO = 224, 256


def upstream_resize(tf, img: np.ndarray) -> np.ndarray:
    """openvla-oft's resize_image_for_policy."""
    x = tf.image.encode_jpeg(img)
    x = tf.io.decode_image(x, expand_animations=False, dtype=tf.uint8)
    x = tf.image.resize(x, (SIZE, SIZE), method="lanczos3", antialias=True)
    return tf.cast(tf.clip_by_value(tf.round(x), 0, 255), tf.uint8).numpy()


def upstream_jpeg(tf, img: np.ndarray, *, accurate: bool = False) -> np.ndarray:
    """The JPEG round trip alone (the first two ops of resize_image_for_policy); ``accurate``: decoded with
    ``decode_jpeg(dct_method="INTEGER_ACCURATE")`` instead of ``decode_image``'s default IDCT."""
    data = tf.image.encode_jpeg(img)
    if accurate:
        return tf.io.decode_jpeg(data, dct_method="INTEGER_ACCURATE").numpy()
    return tf.io.decode_image(data, expand_animations=False, dtype=tf.uint8).numpy()


def upstream_crop(tf, img: np.ndarray, scale: float = 0.9) -> np.ndarray:
    """openvla-oft's center_crop_image (crop_and_resize with batch size 1)."""
    x = tf.image.convert_image_dtype(tf.convert_to_tensor(img), tf.float32)[None]
    side = tf.reshape(tf.clip_by_value(tf.sqrt(scale), 0, 1), (1,))
    off = (1 - side) / 2
    x = tf.image.crop_and_resize(x, tf.stack([off, off, off + side, off + side], axis=1), tf.range(1), (SIZE, SIZE))[0]
    return tf.image.convert_image_dtype(tf.clip_by_value(x, 0, 1), tf.uint8, saturate=True).numpy()


def frames(n_toy: int, n_synth: int, seed: int = 0) -> dict[str, list[np.ndarray]]:
    """256x256 uint8 frames by kind: toy agent and wrist views of ``n_toy`` scenes, ``n_synth`` of each
    synthetic kind."""
    from cachekit.toy import ToyEnv, expert_action

    rng = np.random.default_rng(seed)
    out: dict[str, list[np.ndarray]] = {
        "toy agentview": [],
        "toy wrist": [],
        "gradient + noise": [],
        "texture + edges": [],
    }
    env = ToyEnv(image_size=LIBERO)
    for k in range(n_toy):
        obs = env.reset(seed=k)
        for _ in range(3 * k):  # a few expert steps: the end effector moves, the wrist view changes
            obs, _ = env.step(expert_action(env))
        out["toy agentview"].append(obs["image"])
        out["toy wrist"].append(obs["wrist_image"])
    yy, xx = np.mgrid[0:LIBERO, 0:LIBERO] / LIBERO
    for _ in range(n_synth):
        a, b = rng.uniform(0, 255, (2, 3))
        base = a + (b - a) * (xx[..., None] * rng.uniform(0.2, 1) + yy[..., None] * rng.uniform(0.2, 1)) / 2
        out["gradient + noise"].append(np.clip(base + rng.normal(0, 6, base.shape), 0, 255).round().astype(np.uint8))
        tex = rng.uniform(60, 190, 3) + sum(
            rng.uniform(10, 30)
            * np.sin(2 * np.pi * (rng.uniform(1, 8) * xx + rng.uniform(1, 8) * yy) + rng.uniform(0, 6.3))[..., None]
            for _ in range(4)
        )
        for _ in range(5):  # objects: flat boxes with hard edges
            r0, c0 = rng.integers(0, LIBERO - 40, 2)
            h, w = rng.integers(12, 60, 2)
            tex[r0 : r0 + h, c0 : c0 + w] = rng.uniform(0, 255, 3)
        out["texture + edges"].append(np.clip(tex + rng.normal(0, 2, tex.shape), 0, 255).round().astype(np.uint8))
    return out


def stats(a: list[np.ndarray], b: list[np.ndarray]) -> dict[str, float]:
    """|a - b| over every channel value: max, mean, and the shares (in %) that differ, differ by > 2, and of pixels."""
    d = np.abs(np.stack(a).astype(np.int16) - np.stack(b).astype(np.int16))
    return {
        "max": int(d.max()),
        "mean": float(d.mean()),
        "pct_values_differ": 100 * float((d > 0).mean()),
        "pct_values_over_2": 100 * float((d > 2).mean()),
        "pct_pixels_differ": 100 * float((d.max(-1) > 0).mean()),
    }


def normalized(teacher, a: list[np.ndarray], b: list[np.ndarray]) -> dict[str, float]:
    """Largest and mean |difference| after the model's normalization (units of the tower's std), per tower
    (collate stacks the towers' channels)."""
    import torch

    def norm(xs):
        return teacher.collate({"inputs/image_primary": torch.from_numpy(np.stack(xs))})["inputs/image_primary"]

    d = (norm(a) - norm(b)).abs()
    return {
        t.name: {"max": float(d[:, 3 * i : 3 * i + 3].max()), "mean": float(d[:, 3 * i : 3 * i + 3].mean())}
        for i, t in enumerate(teacher.config.vision)
    }


def main(argv: list[str] | None = None) -> int:
    """Print the comparison table (and write ``--json``); exit 2 when tensorflow is not importable."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--toy", type=int, default=6, help="toy scenes (an agentview and a wrist frame each; default 6)")
    p.add_argument("--synthetic", type=int, default=6, help="frames of each synthetic kind (default 6)")
    p.add_argument("--json", help="also write the numbers to this file")
    a = p.parse_args(argv)
    try:
        import tensorflow as tf
    except ImportError:
        print(
            "tools/tf_vs_pil.py needs tensorflow (an optional extra, not in the lock): see docs/guide.md",
            file=sys.stderr,
        )
        return 2
    from cachekit.teachers import load_teacher

    plain = load_teacher("oft-7b")  # 224 px, Lanczos, 0.9-area crop: what load_openvla_oft resolves
    jpeg = load_teacher("oft-7b", jpeg_quality=95)
    resize_only = type(plain)(
        plain.config.model_copy(update={"center_crop_scale": 1.0}), name="resize-only", tokenizer=plain.tokenizer
    )
    kinds = frames(a.toy, a.synthetic)
    every = [f for fs in kinds.values() for f in fs]
    up = [upstream_crop(tf, upstream_resize(tf, f)) for f in every]
    tf_jpeg = [upstream_jpeg(tf, f) for f in every]
    pil_jpeg = [jpeg_only(jpeg, f) for f in every]
    tf_resized = [upstream_resize(tf, f) for f in every]
    if not all(
        np.array_equal(resize_only.prepare_image(r), r) for r in tf_resized
    ):  # PIL: a resize to the same size is a copy
        print(
            "prepare_image changed a frame already at 224 px without a crop: "
            "the stage comparisons below would not isolate a stage",
            file=sys.stderr,
        )
        return 1
    rows = {
        "end to end: cachekit --jpeg-quality 95 vs upstream": ([jpeg.prepare_image(f) for f in every], up),
        "end to end: cachekit default (no JPEG) vs upstream": ([plain.prepare_image(f) for f in every], up),
        "JPEG q95 round trip alone (256 px): PIL vs TF": (pil_jpeg, tf_jpeg),
        "the same, TF decoding with INTEGER_ACCURATE (not upstream's)": (
            pil_jpeg,
            [upstream_jpeg(tf, f, accurate=True) for f in every],
        ),
        "resize alone, same decoded input: PIL Lanczos vs TF lanczos3+antialias": (
            [resize_only.prepare_image(j) for j in tf_jpeg],
            tf_resized,
        ),
        "centre crop alone, same 224 input: PIL box bilinear vs TF crop_and_resize": (
            [plain.prepare_image(r) for r in tf_resized],
            [upstream_crop(tf, r) for r in tf_resized],
        ),
    }
    result = {
        "tensorflow": tf.__version__,
        "numpy": np.__version__,
        "pillow": __import__("PIL").__version__,
        "frames": {k: len(v) for k, v in kinds.items()},
        "comparisons": {},
    }
    for name, (ours, theirs) in rows.items():
        entry = {"all": stats(ours, theirs), "normalized": normalized(plain, ours, theirs), "by_kind": {}}
        i = 0
        for kind, fs in kinds.items():
            entry["by_kind"][kind] = stats(ours[i : i + len(fs)], theirs[i : i + len(fs)])
            i += len(fs)
        result["comparisons"][name] = entry
    print(
        f"tensorflow {result['tensorflow']}, numpy {result['numpy']}, pillow {result['pillow']}; frames: "
        + ", ".join(f"{k} {n}" for k, n in result["frames"].items())
    )
    print(
        "| comparison | frames | max | mean | values differ | values > 2 | pixels differ "
        "| after norm, max / mean (dino; siglip) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, e in result["comparisons"].items():
        for kind, s in [("all", e["all"]), *e["by_kind"].items()]:
            nm = (
                "; ".join(f"{v['max']:.3f} / {v['mean']:.4f}" for v in e["normalized"].values())
                if kind == "all"
                else ""
            )
            print(
                f"| {name if kind == 'all' else ''} | {kind} | {s['max']} | {s['mean']:.3f} | "
                f"{s['pct_values_differ']:.1f}% | "
                f"{s['pct_values_over_2']:.2f}% | {s['pct_pixels_differ']:.1f}% | {nm} |"
            )
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2))
    return 0


def jpeg_only(teacher, img: np.ndarray) -> np.ndarray:
    """cachekit's JPEG round trip alone: prepare_image of a teacher at the frame's own size, no crop (the
    resize is then a copy)."""
    cfg = teacher.config.model_copy(update={"image_size": img.shape[0], "center_crop_scale": 1.0})
    return type(teacher)(cfg, name="jpeg-only", tokenizer=teacher.tokenizer).prepare_image(img)


if __name__ == "__main__":
    raise SystemExit(main())
