#!/usr/bin/python3
"""Densification and sampling convergence on the plate pass (examples/plate_pass.json).

Runs `surfgrind simulate` with the contact-point step and the surfel spacing halved in turn and
prints the groove depth at the middle of the pass and the removed volume. Used to choose the
defaults (docs/PROCESS.md).
    /usr/bin/python3 bench/convergence_study.py build/release/service/surfgrind
"""
import json
import os
import subprocess
import sys
import tempfile

import meshio

cli = sys.argv[1]
root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(root, "examples/plate_pass.json")) as f:
    base = json.load(f)

print(f"{'step_mm':>8} {'spacing_mm':>10} {'points':>7} {'depth_mm':>10} {'volume_mm3':>11} {'ms':>8}")
with tempfile.TemporaryDirectory() as tmp:
    for step, spacing in [(1.0, 0.5), (0.5, 0.5), (0.25, 0.5), (0.125, 0.5),
                          (0.5, 0.25), (0.25, 0.25), (0.125, 0.25), (0.25, 0.125)]:
        job = json.loads(json.dumps(base))
        job["cell"]["process"]["maxStepMm"] = step
        job["workpiece"]["sampling"]["spacingMm"] = spacing
        path = os.path.join(tmp, "job.json")
        with open(path, "w") as f:
            json.dump(job, f)
        out = os.path.join(tmp, "out")
        subprocess.run([cli, "simulate", path, "--out", out, "-q"], check=True)
        with open(os.path.join(out, "result.json")) as f:
            r = json.load(f)
        m = meshio.read(os.path.join(out, "surfels.ply"))
        p, d = m.points, m.point_data["d"]
        near = ((p[:, 0] - 50) ** 2 + (p[:, 1] - 25) ** 2) < (0.6 * spacing) ** 2
        depth = 0.2 - float(d[near].mean())
        print(f"{step:8.3f} {spacing:10.3f} {int(r['contactPoints']):7d} {depth:10.6f} "
              f"{r['removedVolumeMm3']:11.4f} {r['timings']['simulateMs']:8.0f}")
