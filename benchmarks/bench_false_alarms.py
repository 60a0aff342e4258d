"""Issue 12: false alarms on many hard absent scenes, and detection on present ones.

Each absent scene is the renderer's own absent scene (distractor pictures, frames, occluders,
shadows, blur, noise, JPEG) with hard decoys added on top, chosen per scene:

* ``partial``: a piece of the marker's own template (25-70 % of its width and height) warped
  at a random pose and size: its real content, but never the whole marker;
* ``shuffled``: the template cut into a 2x2 to 4x4 grid of tiles and put back in a random
  order (the marker's colours, textures and edges, not its layout), warped as a whole;
* ``other``: another photograph (a different procedural picture, or the other marker of the
  run) colour-matched to the marker (per-channel mean and spread of the template in Lab);
* ``mirrored``: the template mirrored left-right (its every texture, the wrong layout);
* ``several``: two or three of the above.

A detection on an absent scene is a false alarm; the score, corner sigma and what the decoy
was are listed for each. Present scenes are the held-out setting's (``_common.heldout_config``,
at the model's camera), for the detection rate beside it. One core; ``--workers`` renders in
parallel processes (ranging stays in this process).

    python benchmarks/bench_false_alarms.py --model run/marker.onnx --absent 5000 --present 300
    python benchmarks/bench_false_alarms.py --model photo/marker.onnx --template photo.png \\
        --width-m 0.3 --height-m 0.3 --hfov 75 --other src/markerdepth/assets/default_marker.png
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import default_marker, heldout_config, md_table, pct, render_set, stderr_progress  # noqa: E402

KINDS = ("partial", "shuffled", "other", "mirrored", "several")


def _colour_match(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``src`` (BGR u8) with each Lab channel's mean and spread set to ``ref``'s."""
    a = cv2.cvtColor(src, cv2.COLOR_BGR2LAB).astype(np.float32)
    b = cv2.cvtColor(ref, cv2.COLOR_BGR2LAB).astype(np.float32)
    for c in range(3):
        am, asd = a[..., c].mean(), a[..., c].std() + 1e-3
        bm, bsd = b[..., c].mean(), b[..., c].std()
        a[..., c] = (a[..., c] - am) * (bsd / asd) + bm
    return cv2.cvtColor(np.clip(a, 0, 255).astype(np.uint8), cv2.COLOR_LAB2BGR)


def _decoy(kind: str, tpl: np.ndarray, others: list[np.ndarray], rng) -> np.ndarray:
    h, w = tpl.shape[:2]
    if kind == "partial":
        fw, fh = rng.uniform(0.25, 0.7, 2)
        x0, y0 = int(rng.uniform(0, 1 - fw) * w), int(rng.uniform(0, 1 - fh) * h)
        return tpl[y0:y0 + max(8, int(fh * h)), x0:x0 + max(8, int(fw * w))].copy()
    if kind == "shuffled":
        n = int(rng.integers(2, 5))
        ys, xs = np.linspace(0, h, n + 1).astype(int), np.linspace(0, w, n + 1).astype(int)
        tiles = [tpl[ys[i]:ys[i + 1], xs[j]:xs[j + 1]] for i in range(n) for j in range(n)]
        order = rng.permutation(len(tiles))
        if np.all(order == np.arange(len(tiles))):
            order = order[::-1]
        out = tpl.copy()
        for k, t in enumerate(order):
            i, j = divmod(k, n)
            out[ys[i]:ys[i + 1], xs[j]:xs[j + 1]] = cv2.resize(tiles[t], (xs[j + 1] - xs[j], ys[i + 1] - ys[i]))
        return out
    if kind == "other":
        return _colour_match(others[int(rng.integers(len(others)))], tpl)
    if kind == "mirrored":
        return tpl[:, ::-1].copy()
    raise ValueError(kind)


def _paste(img: np.ndarray, decoy: np.ndarray, rng) -> None:
    """Warp ``decoy`` into ``img`` at a random size (40-300 px), position, tilt and roll."""
    H, W = img.shape[:2]
    h, w = decoy.shape[:2]
    size = float(np.exp(rng.uniform(np.log(40), np.log(300))))
    s = size / max(h, w)
    cx, cy = rng.uniform(0.15, 0.85) * W, rng.uniform(0.15, 0.85) * H
    a = np.deg2rad(rng.uniform(-30, 30))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = (src - [w / 2, h / 2]) * s @ R.T + [cx, cy]
    dst += rng.normal(0, 0.06 * size, dst.shape)  # perspective
    M = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    warped = cv2.warpPerspective(decoy, M, (W, H), flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), M, (W, H), flags=cv2.INTER_LINEAR)
    gain = rng.uniform(0.7, 1.2)
    m = (mask.astype(np.float32) / 255.0)[..., None]
    img[:] = np.clip(img * (1 - m) + warped * gain * m, 0, 255).astype(np.uint8)


def hard_absent(tpl, others, base_frames, seed: int):
    """``(frame, decoy kinds)`` for each base absent frame, decoys pasted, then re-JPEG'd."""
    rng = np.random.default_rng(seed)
    out = []
    for img in base_frames:
        kind = KINDS[int(rng.integers(len(KINDS)))]
        kinds = [str(k) for k in rng.choice(KINDS[:-1], int(rng.integers(2, 4)), replace=False)] if kind == "several" \
            else [kind]
        img = img.copy()
        for k in kinds:
            _paste(img, _decoy(k, tpl, others, rng), rng)
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.0))
        ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 96))])
        out.append((cv2.imdecode(enc, cv2.IMREAD_COLOR), kinds))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--template", help="the marker's template (default: the bundled default marker)")
    ap.add_argument("--width-m", type=float)
    ap.add_argument("--height-m", type=float)
    ap.add_argument("--hfov", type=float, default=62.0)
    ap.add_argument("--other", action="append", default=[], help="another photo for the 'other' decoys (repeatable)")
    ap.add_argument("--absent", type=int, default=5000)
    ap.add_argument("--present", type=int, default=300)
    ap.add_argument("--chunk", type=int, default=500, help="absent scenes rendered at a time (memory)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args()

    from markerdepth.data_gen.default_marker import make_default_marker
    from markerdepth.analysis.evaluate import is_wrong_region
    from markerdepth.formats.imageio import read_image
    from markerdepth.runtime.ranger import Ranger

    if args.template:
        tpl = read_image(args.template, gray=False)
        w_m, h_m = args.width_m, args.height_m
    else:
        tpl, marker = default_marker()
        w_m, h_m = marker.width_m, marker.height_m
    others = [make_default_marker(480, 360, seed=s) for s in (7, 31, 123)] + \
        [read_image(p, gray=False) for p in args.other]
    cfg = dict(hfov_deg=(args.hfov, args.hfov))
    r = Ranger(args.model, hfov_deg=args.hfov, threads=1)

    t0 = time.perf_counter()
    alarms, by_kind = [], {k: [0, 0] for k in KINDS}
    done = 0
    bar = stderr_progress("hard absent", args.absent)
    while done < args.absent:
        n = min(args.chunk, args.absent - done)
        base, _ = render_set(tpl, w_m, h_m, heldout_config(absent_fraction=1.0, **cfg), n,
                             914_000_001 + 7919 * args.seed + done, "base absent")
        for i, (img, kinds) in enumerate(hard_absent(tpl, others, base, 914_500_001 + args.seed * 7919 + done)):
            res = r.range(img)
            key = "several" if len(kinds) > 1 else kinds[0]
            by_kind[key][0] += 1
            if res["found"]:
                by_kind[key][1] += 1
                alarms.append({"scene": done + i, "kinds": kinds, "score": res["score"],
                               "corner_sigma_px": res["corner_sigma_px"], "range_m": res["range_m"]})
            bar.update(1)
        done += n
    bar.close()
    t_absent = time.perf_counter() - t0

    frames, labels = render_set(tpl, w_m, h_m, heldout_config(**cfg), args.present, 913_100_001, "present")
    found = wrong = 0
    for img, lab in zip(frames, labels):
        res = r.range(img)
        if res["found"]:
            if is_wrong_region(np.asarray(res["corners_px"]), np.asarray(lab["corners_px"])):
                wrong += 1
            else:
                found += 1
    print(f"{args.model}: {args.absent} hard absent scenes ({t_absent:.0f} s), {args.present} present scenes\n")
    rows = [[k, n, a, pct(a / n if n else None, 2)] for k, (n, a) in by_kind.items()]
    rows.append(["all", args.absent, len(alarms), pct(len(alarms) / args.absent if args.absent else None, 3)])
    print(md_table(["decoy", "scenes", "false alarms", "rate"], rows))
    print(f"\npresent scenes: {pct(found / args.present if args.present else None)} detected with correct corners, "
          f"{wrong} wrong regions")
    for a in alarms[:20]:
        print(f"  false alarm: scene {a['scene']} ({'+'.join(a['kinds'])}) score {a['score']:.3f} "
              f"corner sigma {a['corner_sigma_px']} range {a['range_m']:.2f} m")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "absent": args.absent, "by_kind": by_kind,
                                               "false_alarms": alarms, "present": args.present,
                                               "detected": found / args.present if args.present else None,
                                               "wrong": wrong}, indent=1))


if __name__ == "__main__":
    main()
