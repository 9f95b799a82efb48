"""The runtime's rigid-block rocking against Housner's equation; not a test (the test is
tests/test_physics_validation.py).  Prints, per one-sine pulse frequency, Housner's smallest
overturning amplitude (quake_addon.seismic.rocking_block) and the smallest one of the runtime
(``run_build``: the inertial-force path, 60 fps x 2 substeps, a 0.3 x 0.5 x 1.8 m block of
friction 1 on a floor of friction 1, restitution 0), found on a grid of ``--step`` (fraction of
Housner's value) from ``--from`` to ``--to`` (then steps of 0.1 up to ``--max`` when nothing
toppled on it), and writes ``rocking.json`` and ``rocking.png``.

    .venv/bin/python scripts/rocking_validation.py [--freqs 0.5,1,2,4] [--out out/rocking]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import blender_fixtures as bf  # noqa: E402
from quake_addon.seismic.rocking_block import G, minimum_overturning_g  # noqa: E402

BLOCK = (0.3, 0.5, 1.8)


def bullet_toppled(cases: dict, work: Path) -> dict:
    """name -> (scene, motion): whether the runtime toppled the block, in one bpy process."""
    code = textwrap.dedent(f"""
        import json, sys
        import bpy
        from quake_addon.blender.session import run_build
        cases = {json.dumps({k: [str(a), str(b)] for k, (a, b) in cases.items()})}
        res = {{}}
        for name, (scene, motion) in cases.items():
            s = run_build(scene, motion, {str(work / 'runs')!r} + "/" + name, settle_s=1.0, stability_s=0.5,
                          camera=False, progress=None)
            res[name] = s["objects"][0]["toppled"]
        print("RESULT " + json.dumps(res))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
    if r.returncode or not line:
        raise SystemExit(f"the bpy run failed:\n{r.stderr[-3000:]}")
    return json.loads(line[-1][7:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--freqs", default="0.5,1,2,4")
    ap.add_argument("--from", dest="lo", type=float, default=0.80)
    ap.add_argument("--to", dest="hi", type=float, default=1.20)
    ap.add_argument("--step", type=float, default=0.025)
    ap.add_argument("--max", type=float, default=2.0, help="coarse steps of 0.1 up to this factor when "
                    "nothing topples on the fine grid")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "rocking")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    b, _, h = BLOCK
    factors = np.round(np.arange(a.lo, a.hi + 1e-9, a.step), 4)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        scene = work / "block"
        bf.build_block_model(scene, BLOCK, floor_friction=1.0, block_friction=1.0)
        for f in (float(x) for x in a.freqs.split(",")):
            ref = minimum_overturning_g(f, b, h, top=12.0 if f >= 4 else 2.5, steps=1200 if f >= 4 else 300)
            tried, top, first = [], {}, None
            # the fine grid, then (when nothing toppled on it) coarser steps up to --max
            for grid in (factors, np.round(np.arange(a.hi + 0.1, a.max + 1e-9, 0.1), 4)):
                cases = {f"x{k:g}": (scene, bf.sine_pulse_motion(work / f"p{f:g}_{k:g}.npz", k * ref * G, f))
                         for k in grid}
                top.update(bullet_toppled(cases, work))
                tried.extend(grid)
                first = next((k for k in tried if top[f"x{k:g}"]), None)
                if first is not None:
                    break
            rows.append({"frequency_hz": f, "housner_g": ref, "runtime_g": None if first is None else first * ref,
                         "ratio": first, "toppled": {str(k): top[f"x{k:g}"] for k in tried}})
            print(f"{f:4g} Hz: Housner {ref:.3f} g, runtime {'-' if first is None else f'{first * ref:.3f} g'} "
                  f"({'-' if first is None else f'{first:.3f}'} x)", flush=True)
    (a.out / "rocking.json").write_text(json.dumps({"block_m": BLOCK, "rows": rows}, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    fs = [r["frequency_hz"] for r in rows]
    ax.plot(fs, [r["housner_g"] for r in rows], "o-", label="Housner (rocking_block)")
    ax.plot(fs, [r["runtime_g"] or np.nan for r in rows], "s--", label="runtime (Bullet, 120 Hz)")
    ax.axhline(b / h, color="0.6", lw=0.8, label="b / h")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("one-sine pulse frequency (Hz)")
    ax.set_ylabel("smallest overturning amplitude (g)")
    ax.set_title("0.3 x 1.8 m block", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out / "rocking.png", dpi=90)
    print(f"wrote {a.out / 'rocking.json'} and {a.out / 'rocking.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
