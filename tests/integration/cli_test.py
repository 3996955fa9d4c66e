#!/usr/bin/python3
"""End-to-end tests of `surfgrind model`: the real CLI on job files, its outputs read back with
third-party readers (VTK's vtkPLYReader, which ParaView uses; meshio; pypng). Expected values come
from the geometry of the inputs, never from earlier output."""
import argparse
import json
import math
import os
import shutil
import stat
import struct
import subprocess
import sys
import tempfile
import unittest

ARGS = None

PLATE = {
    "workpiece": {
        "design": {"patches": [{
            "degreeU": 1, "degreeV": 1, "countU": 2, "countV": 2,
            "knotsU": [0, 0, 1, 1], "knotsV": [0, 0, 1, 1],
            "controlPointsMm": [{"x": 0, "y": 0, "z": 0}, {"x": 100, "y": 0, "z": 0},
                                {"x": 0, "y": 50, "z": 0}, {"x": 100, "y": 50, "z": 0}]}]},
        "stock": {"uniformAllowanceMm": 0.2},
        "sampling": {"spacingMm": 0.25},
    },
    "tolerance": {"lowerMm": -0.02, "upperMm": 0.02},
}


def run_cli(*args, prefix=()):
    return subprocess.run([*prefix, ARGS.cli, *args], capture_output=True, text=True, timeout=300)


def unprivileged_prefix(test):
    """The command prefix that runs the CLI without the power to ignore file permissions: none
    for a normal user; as root (who reads and writes whatever the mode bits say), setpriv to
    nobody. Skips the test where neither is possible."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    prefix = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"] if setpriv else None
    if not prefix or subprocess.run([*prefix, "true"], capture_output=True).returncode != 0:
        test.skipTest("running as root without a working setpriv to drop the privilege")
    return prefix


def position(text, at):
    """1-based line and column of text[at], as an editor shows them."""
    return text.count("\n", 0, at) + 1, at - text.rfind("\n", 0, at)


def write_binary_stl(path, triangles):
    with open(path, "wb") as f:
        f.write(b"solid written by the test, binary despite this word".ljust(80, b" "))
        f.write(struct.pack("<I", len(triangles)))
        for tri in triangles:
            f.write(struct.pack("<3f", 0, 0, 0))
            for v in tri:
                f.write(struct.pack("<3f", *v))
            f.write(b"\0\0")


def read_vtk_ply(path):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy
    r = vtk.vtkPLYReader()
    r.SetFileName(path)
    r.Update()
    out = r.GetOutput()
    return vtk_to_numpy(out.GetPoints().GetData()), out


class Workdir(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory(prefix="surfgrind_cli_")
        self.dir = self.tmp.name

    def tearDown(self):
        self.tmp.cleanup()

    def job(self, job, name="job.json"):
        path = os.path.join(self.dir, name)
        with open(path, "w") as f:
            f.write(job if isinstance(job, str) else json.dumps(job, indent=1))
        return path

    def model(self, job):
        out = os.path.join(self.dir, "out")
        res = run_cli("model", self.job(job), "--out", out)
        return res, out


class PlateExample(Workdir):
    def test_bundled_example_runs_and_its_outputs_read_back_in_third_party_readers(self):
        out = os.path.join(self.dir, "out")
        res = run_cli("model", os.path.join(ARGS.source, "examples/plate.json"), "--out", out)
        self.assertEqual(res.returncode, 0, res.stderr)
        self.assertIn("surfels", res.stdout)
        with open(os.path.join(out, "report.json")) as f:
            report = json.load(f)
        # 100 x 50 mm at 0.25 mm: a 401 x 201 grid. Boundary re-sampling at e = 0.125 mm puts 2400
        # surfels on the 300 mm perimeter, of which every second one coincides with a grid surfel.
        self.assertEqual(int(report["gridSurfelCount"]), 401 * 201)
        self.assertEqual(int(report["boundarySurfelCount"]), 1200)
        n = int(report["surfelCount"])
        self.assertEqual(n, 401 * 201 + 1200)
        self.assertEqual(int(report["noHitCount"]), 0)
        # A 0.2 mm allowance against a +-0.02 mm band: everything is undercut.
        self.assertEqual(int(report["classes"]["undercutCount"]), n)
        self.assertAlmostEqual(report["classes"]["undercutAreaShare"], 1.0)
        self.assertAlmostEqual(report["classes"]["totalAreaMm2"], 5000.0, delta=0.05)
        for k in ("minMm", "maxMm", "meanMm", "rmsMm"):
            self.assertAlmostEqual(report["error"][k], 0.2, places=6)
        pts, poly = read_vtk_ply(os.path.join(out, "surfels.ply"))
        self.assertEqual(len(pts), n)
        self.assertAlmostEqual(float(pts[:, 2].min()), 0.2, places=5)
        self.assertAlmostEqual(float(pts[:, 2].max()), 0.2, places=5)
        self.assertAlmostEqual(float(pts[:, 0].max()), 100.0, places=4)
        self.assertIsNotNone(poly.GetPointData().GetNormals())
        import meshio
        m = meshio.read(os.path.join(out, "surfels.ply"))
        self.assertEqual(set(m.point_data) >= {"nx", "ny", "nz", "d", "cls", "red", "green", "blue"},
                         True)
        self.assertTrue((m.point_data["cls"] == 1).all())
        self.assertAlmostEqual(float(m.point_data["d"].mean()), 0.2, places=6)
        import png
        with open(os.path.join(out, "error_map.png"), "rb") as f:
            w, h, rows, info = png.Reader(file=f).asRGB8()
            rows = [bytes(r) for r in rows]
        self.assertEqual((w, h), (1280, 800))
        # The part fills the middle of the left of the image: all of it undercut (red to yellow).
        r, g, b = rows[h // 2][w * 3 // 8 * 3: w * 3 // 8 * 3 + 3]
        self.assertGreater(r, 120)
        self.assertGreater(r, b + 60)

    def test_json_flag_prints_the_report(self):
        out = os.path.join(self.dir, "out")
        res = run_cli("model", os.path.join(ARGS.source, "examples/plate.json"), "--out", out,
                      "--json")
        self.assertEqual(res.returncode, 0, res.stderr)
        self.assertEqual(int(json.loads(res.stdout)["surfelCount"]), 401 * 201 + 1200)


class MeshStock(Workdir):
    def test_tilted_stock_mesh_splits_the_plate_into_ok_and_undercut_halves(self):
        # Stock z = 0.01 + 0.0002 x: above the 0.02 mm upper limit exactly where x > 50 mm.
        z = lambda x: 0.01 + 0.0002 * x
        corners = [(-10, -10), (110, -10), (110, 60), (-10, 60)]
        p = [(x, y, z(x)) for x, y in corners]
        write_binary_stl(os.path.join(self.dir, "stock.stl"), [(p[0], p[1], p[2]), (p[0], p[2], p[3])])
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["stock"] = {"meshFile": "stock.stl"}  # relative to the job's folder
        job["workpiece"]["sampling"]["spacingMm"] = 0.5
        res, out = self.model(job)
        self.assertEqual(res.returncode, 0, res.stderr)
        with open(os.path.join(out, "report.json")) as f:
            c = json.load(f)["classes"]
        self.assertAlmostEqual(c["undercutAreaShare"], 0.5, delta=0.006)  # one grid column
        self.assertAlmostEqual(c["okAreaShare"], 0.5, delta=0.006)
        self.assertEqual(int(c["gougeCount"]), 0)
        import meshio
        m = meshio.read(os.path.join(out, "surfels.ply"))
        x, d = m.points[:, 0], m.point_data["d"]
        self.assertLess(abs(d - z(x)).max(), 2e-5)
        # Displaced normals are the stock plane's normal, (-0.0002, 0, 1) normalised.
        nx = m.point_data["nx"]
        self.assertLess(abs(nx + 0.0002).max(), 2e-5)

    def test_stock_missing_over_part_of_the_plate_is_reported_as_no_hit(self):
        p = [(-10, -10, 0.1), (40, -10, 0.1), (40, 60, 0.1), (-10, 60, 0.1)]
        write_binary_stl(os.path.join(self.dir, "half.stl"), [(p[0], p[1], p[2]), (p[0], p[2], p[3])])
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["stock"] = {"meshFile": "half.stl"}
        job["workpiece"]["sampling"]["spacingMm"] = 1.0
        res, out = self.model(job)
        self.assertEqual(res.returncode, 0, res.stderr)
        with open(os.path.join(out, "report.json")) as f:
            r = json.load(f)
        self.assertAlmostEqual(r["classes"]["noStockAreaShare"], 0.6, delta=0.02)
        self.assertEqual(int(r["noHitCount"]), int(r["classes"]["noStockCount"]))
        self.assertIn("no stock hit", res.stdout)


class StepDesign(Workdir):
    def test_step_solid_with_a_hole_is_sampled_on_its_faces_inside_their_trims(self):
        step = os.path.join(self.dir, "block.step")
        subprocess.run([ARGS.step_fixture, step], check=True)
        job = {"workpiece": {"design": {"stepFile": "block.step"},
                             "stock": {"uniformAllowanceMm": 0.1},
                             "sampling": {"spacingMm": 0.5}},
               "tolerance": {"lowerMm": -0.05, "upperMm": 0.05}}
        res, out = self.model(job)
        self.assertEqual(res.returncode, 0, res.stderr)
        with open(os.path.join(out, "report.json")) as f:
            r = json.load(f)
        self.assertEqual(r["patchCount"], 7)  # 6 box faces, one hole wall
        # Box 40 x 30 x 20, less two discs of radius 5, plus the hole's wall.
        area = 2 * (40 * 30 + 40 * 20 + 30 * 20) - 2 * math.pi * 25 + 2 * math.pi * 5 * 20
        self.assertAlmostEqual(r["classes"]["totalAreaMm2"], area, delta=0.02 * area)
        import meshio
        m = meshio.read(os.path.join(out, "surfels.ply"))
        n = m.points.shape[0]
        nrm = [m.point_data[k] for k in ("nx", "ny", "nz")]
        worst = 0.0
        for i in range(0, n, 7):
            # Uniform allowance: the displaced normal is the design normal; step back to the base.
            b = [m.points[i][k] - 0.1 * nrm[k][i] for k in range(3)]
            on_box = min(abs(b[0]), abs(b[0] - 40), abs(b[1]), abs(b[1] - 30), abs(b[2]), abs(b[2] - 20))
            inside_box = -1e-3 <= b[0] <= 40.001 and -1e-3 <= b[1] <= 30.001 and -1e-3 <= b[2] <= 20.001
            rho = math.hypot(b[0] - 20, b[1] - 15)
            on_wall = abs(rho - 5)
            self.assertTrue(inside_box, b)
            if on_wall < 1e-3 and on_box > 1e-3:
                # The hole wall's outward normal points into the hole, toward the axis.
                self.assertLess(nrm[0][i] * (b[0] - 20) + nrm[1][i] * (b[1] - 15), 0)
            else:
                self.assertGreater(rho, 5 - 1e-3, "no surfel inside the hole")
                worst = max(worst, on_box)
        self.assertLess(worst, 1e-3)


class Simulate(Workdir):
    def test_plate_pass_removes_hammanns_volume_and_is_rejected_for_undercut(self):
        out = os.path.join(self.dir, "out")
        res = run_cli("simulate", os.path.join(ARGS.source, "examples/plate_pass.json"), "--out", out,
                      "--trace", "0,120", "--snapshot-every", "100")
        self.assertEqual(res.returncode, 0, res.stderr)
        with open(os.path.join(out, "result.json")) as f:
            r = json.load(f)
        # Hammann over a straight pass: C_A K_A k_t V_b F L / V_w, V_b = 20 m/s = 20000 mm/s.
        expected = 2.5e-5 * 1.0 * 1.0 * 20000 * 20 * 60 / 10
        self.assertAlmostEqual(r["removedVolumeMm3"], expected, delta=0.01 * expected)
        self.assertEqual(r["verdict"], "REJECTED")  # one pass cannot take 0.2 mm off the plate
        self.assertTrue(any("undercut" in reason for reason in r["reasons"]))
        self.assertEqual(int(r["contactPoints"]), 241)  # 60 mm at the default 0.25 mm step
        force = r["forces"][0]
        self.assertAlmostEqual(force["minN"], 20, delta=2e-5)
        self.assertAlmostEqual(force["maxN"], 20, delta=2e-5)
        self.assertGreaterEqual(len(r["problemRegions"]), 1)
        for k in ("0", "120"):
            with open(os.path.join(out, "trace", k + ".csv")) as f:
                header = f.readline().strip()
                rows = f.readlines()
            self.assertEqual(header, "x_mm,y_mm,penetration_mm,pressure_mpa,removal_mm")
            self.assertEqual(len(rows), 64 * 64)
            self.assertTrue(os.path.exists(os.path.join(out, "trace", k + ".png")))
        # Force balance in the trace: the pressures integrate to the programmed 20 N.
        cells = [list(map(float, row.split(","))) for row in rows]
        dx = abs(cells[1][0] - cells[0][0])
        dy = abs(cells[64][1] - cells[0][1])
        force_from_trace = sum(c[3] for c in cells if c[3] == c[3]) * dx * dy
        self.assertAlmostEqual(force_from_trace, 20.0, delta=0.01)
        self.assertTrue(os.path.exists(os.path.join(out, "snapshots", "100.png")))
        self.assertTrue(os.path.exists(os.path.join(out, "surfels.ply")))
        self.assertTrue(os.path.exists(os.path.join(out, "error_map.png")))

    def test_a_clamp_in_the_wheels_way_is_a_collision_that_rejects(self):
        with open(os.path.join(ARGS.source, "examples/plate_pass.json")) as f:
            job = json.load(f)
        # A 10 x 10 x 5 mm clamp at x 85..95: the wheel at the pass end (x = 80) reaches x = 101.
        x0, x1, y0, y1, z0, z1 = 85, 95, 20, 30, 0, 5
        v = [(x1 if k & 1 else x0, y1 if k & 2 else y0, z1 if k & 4 else z0) for k in range(8)]
        faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                 (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
        write_binary_stl(os.path.join(self.dir, "clamp.stl"), [tuple(v[i] for i in f) for f in faces])
        job["cell"]["fixtures"] = [{"name": "clamp", "meshFile": "clamp.stl"}]
        res, out = self.model_sim(job)
        self.assertEqual(res.returncode, 0, res.stderr)
        with open(os.path.join(out, "result.json")) as f:
            r = json.load(f)
        self.assertGreater(int(r["collisionPoints"]), 0)
        self.assertTrue(any("fixture 'clamp'" in w["what"] for w in r["warnings"]))
        self.assertTrue(any("collide" in reason for reason in r["reasons"]))
        self.assertEqual(r["verdict"], "REJECTED")

    def test_bad_programs_name_the_field(self):
        with open(os.path.join(ARGS.source, "examples/plate_pass.json")) as f:
            base = json.load(f)

        def with_point(**changes):
            job = json.loads(json.dumps(base))
            job["program"]["paths"][0]["points"][1].update(changes)
            return job

        cases = [
            (with_point(feedMmPerS=0), "program.paths[0].points[1].feedMmPerS"),
            (with_point(forceN=-1), "program.paths[0].points[1].forceN"),
            (with_point(orientation={"w": 0.5, "x": 0, "y": 0, "z": 0}),
             "program.paths[0].points[1].orientation"),
            (with_point(positionMm={"x": 80, "y": 25, "z": 900}), "program.paths[0].points[1].positionMm"),
        ]
        empty = json.loads(json.dumps(base))
        empty["program"]["paths"][0]["points"] = []
        cases.append((empty, "program.paths[0].points"))
        for job, field in cases:
            res, _ = self.model_sim(job)
            self.assertEqual(res.returncode, 3, res.stderr)
            self.assertIn(field, res.stderr)

    def model_sim(self, job):
        out = os.path.join(self.dir, "out")
        return run_cli("simulate", self.job(job), "--out", out), out


class BadInput(Workdir):
    def expect_error(self, job, code, *needles):
        res, out = self.model(job)
        self.assertEqual(res.returncode, code, res.stderr)
        for needle in needles:
            self.assertIn(needle, res.stderr)
        self.assertNotIn("internal error", res.stderr)
        return res

    def test_missing_job_file_exits_4_and_names_it(self):
        res = run_cli("model", os.path.join(self.dir, "nope.json"), "--out", self.dir)
        self.assertEqual(res.returncode, 4)
        self.assertIn("nope.json", res.stderr)

    def test_usage_error_exits_2(self):
        self.assertEqual(run_cli("model").returncode, 2)
        self.assertEqual(run_cli("frobnicate").returncode, 2)

    def test_nan_control_point(self):
        job = json.dumps(PLATE).replace('{"x": 100, "y": 0, "z": 0}', '{"x": "NaN", "y": 0, "z": 0}')
        self.expect_error(job, 3, "workpiece.design.patches[0].controlPointsMm[1]", "not finite")

    def test_knot_vector_of_the_wrong_length(self):
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["design"]["patches"][0]["knotsU"] = [0, 0, 0, 1, 1]
        self.expect_error(job, 3, "workpiece.design.patches[0].knotsU", "has 5 knots")

    def test_degenerate_patch(self):
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["design"]["patches"][0]["controlPointsMm"] = [{"x": 1, "y": 1, "z": 1}] * 4
        self.expect_error(job, 3, "workpiece.design.patches[0]", "degenerate")

    def test_non_positive_spacing(self):
        for h in (0, -0.25):
            job = json.loads(json.dumps(PLATE))
            job["workpiece"]["sampling"]["spacingMm"] = h
            self.expect_error(job, 3, "workpiece.sampling.spacingMm", "expected > 0")

    def test_lower_above_upper(self):
        job = json.loads(json.dumps(PLATE))
        job["tolerance"] = {"lowerMm": 0.1, "upperMm": 0.02}
        self.expect_error(job, 3, "tolerance", "lowerMm (0.1) is above upperMm (0.02)")

    def test_unknown_field(self):
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["samplng"] = {}
        self.expect_error(job, 3, "samplng")

    def test_missing_stock_mesh(self):
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["stock"] = {"meshFile": "missing.stl"}
        self.expect_error(job, 4, "workpiece.stock.meshFile", "missing.stl")

    def test_empty_and_broken_meshes(self):
        with open(os.path.join(self.dir, "empty.ply"), "w"):
            pass
        with open(os.path.join(self.dir, "broken.stl"), "wb") as f:
            f.write(b"\0" * 80 + struct.pack("<I", 1000) + b"\1" * 100)  # truncated binary STL
        for name in ("empty.ply", "broken.stl"):
            job = json.loads(json.dumps(PLATE))
            job["workpiece"]["stock"] = {"meshFile": name}
            self.expect_error(job, 3, "workpiece.stock.meshFile", name)

    def test_garbage_step_file(self):
        with open(os.path.join(self.dir, "junk.step"), "w") as f:
            f.write("this is not ISO-10303-21\n")
        job = json.loads(json.dumps(PLATE))
        job["workpiece"]["design"] = {"stepFile": "junk.step"}
        self.expect_error(job, 3, "workpiece.design.stepFile", "junk.step")


class OutputFolder(Workdir):
    """--out is created and checked before the job's files are loaded and the work is done."""

    def plate_pass_with_missing_stock(self):
        # Loading this workpiece fails (exit 4), so an --out error proves it came first.
        with open(os.path.join(ARGS.source, "examples/plate_pass.json")) as f:
            job = json.load(f)
        job["workpiece"]["stock"] = {"meshFile": "missing.stl"}
        return self.job(job)

    def test_out_under_a_regular_file_is_reported_before_loading(self):
        job = self.plate_pass_with_missing_stock()
        blocker = os.path.join(self.dir, "file.txt")
        open(blocker, "w").close()
        out = os.path.join(blocker, "sub")
        for cmd in ("simulate", "model"):
            res = run_cli(cmd, job, "--out", out)
            self.assertEqual(res.returncode, 3, cmd + ": " + res.stderr)
            self.assertIn(out + ": cannot be created: Not a directory", res.stderr)
            self.assertIn(blocker + " is a file, in the way", res.stderr)
            self.assertNotIn("missing.stl", res.stderr)

    def test_unwritable_out_is_reported_before_loading(self):
        prefix = unprivileged_prefix(self)
        os.chmod(self.dir, 0o755)  # nobody may read the job in it
        job = self.plate_pass_with_missing_stock()
        out = os.path.join(self.dir, "out")
        os.mkdir(out)
        os.chmod(out, 0o555)
        for cmd in ("simulate", "model"):
            res = run_cli(cmd, job, "--out", out, prefix=prefix)
            self.assertEqual(res.returncode, 3, cmd + ": " + res.stderr)
            self.assertIn(out + ": cannot be written to: Permission denied", res.stderr)
            self.assertNotIn("missing.stl", res.stderr)
            self.assertEqual(os.listdir(out), [])  # the probe file is gone too

    def test_a_file_in_the_way_of_trace_or_snapshots_exits_3_and_names_it(self):
        job = os.path.join(ARGS.source, "examples/plate_pass.json")
        for sub, flags in (("trace", ["--trace", "0"]), ("snapshots", ["--snapshot-every", "10"])):
            out = os.path.join(self.dir, "out-" + sub)
            os.mkdir(out)
            open(os.path.join(out, sub), "w").close()
            res = run_cli("simulate", job, "--out", out, *flags)
            self.assertEqual(res.returncode, 3, res.stderr)
            self.assertIn(os.path.join(out, sub) + ": cannot be created: ", res.stderr)
            self.assertIn("(a file is in the way)", res.stderr)
            self.assertNotIn("internal error", res.stderr)

    def test_out_and_its_subfolders_are_created(self):
        out = os.path.join(self.dir, "a", "b")
        res = run_cli("simulate", os.path.join(ARGS.source, "examples/plate_pass.json"), "--out", out,
                      "--trace", "3", "--snapshot-every", "1000", "-q")
        self.assertEqual(res.returncode, 0, res.stderr)
        self.assertTrue(os.path.isdir(os.path.join(out, "snapshots")))
        self.assertEqual(sorted(os.listdir(os.path.join(out, "trace"))), ["3.csv", "3.png"])
        self.assertFalse([n for n in os.listdir(out) if n.startswith(".")])  # no probe left

    def test_empty_out_says_so(self):
        for cmd, job in (("model", "examples/plate.json"), ("simulate", "examples/plate_pass.json")):
            res = run_cli(cmd, os.path.join(ARGS.source, job), "--out", "")
            self.assertEqual(res.returncode, 3, res.stderr)
            self.assertIn("--out: empty path", res.stderr)


class JobFileAccess(Workdir):
    def test_a_directory_as_the_job_file_exits_3(self):
        for cmd in ("model", "simulate"):
            res = run_cli(cmd, self.dir, "--out", os.path.join(self.dir, "out"))
            self.assertEqual(res.returncode, 3, res.stderr)
            self.assertIn(self.dir + ": is a directory", res.stderr)

    def test_an_unreadable_job_file_exits_3_with_the_reason(self):
        prefix = unprivileged_prefix(self)
        os.chmod(self.dir, 0o777)
        job = self.job(PLATE)
        os.chmod(job, 0)
        res = run_cli("model", job, "--out", os.path.join(self.dir, "out"), prefix=prefix)
        self.assertEqual(res.returncode, 3, res.stderr)
        self.assertIn(job + ": cannot be read: Permission denied", res.stderr)

    def test_only_a_missing_job_file_is_exit_4(self):
        missing = os.path.join(self.dir, "nope.json")
        res = run_cli("simulate", missing, "--out", os.path.join(self.dir, "out"))
        self.assertEqual(res.returncode, 4, res.stderr)
        self.assertIn(missing + ": no such file", res.stderr)


class StrictJson(Workdir):
    """Job files are RFC 8259 JSON: protobuf's lenient extensions are refused with a position."""

    def test_every_bundled_example_parses(self):
        for name in sorted(os.listdir(os.path.join(ARGS.source, "examples"))):
            if name.endswith(".json"):
                # Parsed and checked up to the output folder, which is the first thing refused.
                res = run_cli("model", os.path.join(ARGS.source, "examples", name), "--out", "")
                self.assertEqual(res.returncode, 3, name + ": " + res.stderr)
                self.assertIn("--out: empty path", res.stderr, name)

    def test_a_utf8_byte_order_mark_is_accepted(self):
        job = self.job("\ufeff" + json.dumps(PLATE, indent=1))
        with open(job, "rb") as f:
            self.assertEqual(f.read(3), b"\xef\xbb\xbf")
        res = run_cli("model", job, "--out", os.path.join(self.dir, "out"), "-q")
        self.assertEqual(res.returncode, 0, res.stderr)

    def test_lenient_json_is_refused_with_line_column_and_reason(self):
        good = json.dumps(PLATE, indent=1)
        # (text of the plate job, what replaces it, the first text from there on that is at
        # fault, the reason)
        cases = [
            ('"upperMm": 0.02', '"upperMm": 0.02,', ",", "trailing comma before '}'"),
            ('1\n     ],\n     "knotsV"', '1,\n     ],\n     "knotsV"', ",",
             "trailing comma before ']'"),
            ('"lowerMm": -0.02', "'lowerMm': -0.02", "'", "strings must use double quotes"),
            ('"spacingMm": 0.25', '"spacingMm": \'0.25\'', "'", "strings must use double quotes"),
            ('"lowerMm": -0.02', "lowerMm: -0.02", "l", "object keys must be quoted strings"),
            ('"tolerance": {', '"tolerance": { // the band', "/", "comments are not allowed"),
            ('"lowerMm": -0.02,', '"lowerMm": -0.02', '"upperMm"',
             "expected ',' or '}' after an object member, found '\"'"),
            ('"lowerMm": -0.02', '"lowerMm": -.02', ".", "expected a digit after '-'"),
        ]
        for old, new, at, reason in cases:
            self.assertEqual(good.count(old), 1, old)
            text = good.replace(old, new)
            line, col = position(text, text.index(at, text.index(new)))
            job = self.job(text)
            res = run_cli("model", job, "--out", os.path.join(self.dir, "out"))
            self.assertEqual(res.returncode, 3, new + ": " + res.stderr)
            self.assertIn("%s:%d:%d: is not a valid job: %s" % (job, line, col, reason), res.stderr)
            self.assertNotIn("internal error", res.stderr)


class SimulateExitCode(Workdir):
    def run_plate_pass(self, band_mm, *flags):
        with open(os.path.join(ARGS.source, "examples/plate_pass.json")) as f:
            job = json.load(f)
        job["tolerance"] = {"lowerMm": -band_mm, "upperMm": band_mm}
        out = os.path.join(self.dir, "out")
        res = run_cli("simulate", self.job(job), "--out", out, *flags)
        result = os.path.join(out, "result.json")
        self.assertTrue(os.path.exists(result), res.stderr)  # written whatever the exit code
        with open(result) as f:
            return res, json.load(f)["verdict"]

    def test_rejected_exits_0_unless_exit_by_verdict_is_given(self):
        res, verdict = self.run_plate_pass(0.02)
        self.assertEqual((res.returncode, verdict), (0, "REJECTED"), res.stderr)
        self.assertIn("verdict    REJECTED", res.stdout)
        res, verdict = self.run_plate_pass(0.02, "--exit-by-verdict")
        self.assertEqual((res.returncode, verdict), (7, "REJECTED"), res.stderr)
        self.assertIn("verdict    REJECTED", res.stdout)

    def test_exit_by_verdict_exits_0_on_pass(self):
        res, verdict = self.run_plate_pass(0.5, "--exit-by-verdict")
        self.assertEqual((res.returncode, verdict), (0, "PASS"), res.stderr)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--cli", required=True)
    parser.add_argument("--step-fixture", required=True)
    parser.add_argument("--source", required=True)
    ARGS, rest = parser.parse_known_args()
    result = unittest.main(argv=[sys.argv[0], "-v", *rest], exit=False).result
    failed = len(result.failures) + len(result.errors)
    print(f"{result.testsRun - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)
