#!/usr/bin/python3
"""End-to-end tests of the CLI's client subcommands against the real daemon: surfgrindd on
127.0.0.1 port 0 with a fresh store, driven only through `surfgrind submit|watch|result|query|
release|jobs|cells|workpieces`. Expected values come from elsewhere: the verdict from the offline
`surfgrind simulate` of the same job, surfel errors and classes from the downloaded PLY read here
with struct, PNG and PLY structure from their specifications, exit codes from docs/CLI.md."""
import argparse
import json
import math
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import unittest

ARGS = None
EXIT = {"ok": 0, "usage": 2, "invalid": 3, "not_found": 4, "precondition": 6, "rejected": 7,
        "unavailable": 8, "auth": 9, "failed": 10}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run_cli(*args, server=None, env=None, timeout=300):
    e = dict(os.environ)
    e.pop("SURFGRIND_TOKEN", None)
    e["SURFGRIND_SERVER"] = server or DAEMON.address
    e.update(env or {})
    return subprocess.run([ARGS.cli, *args], capture_output=True, text=True, timeout=timeout,
                          env=e)


def json_lines(text):
    return [json.loads(line) for line in text.splitlines() if line.strip()]


class Daemon:
    """surfgrindd on 127.0.0.1 port 0 with its own store; the port is read from its stdout."""

    def __init__(self, config=None, extra=()):
        self.tmp = tempfile.TemporaryDirectory(prefix="surfgrind_daemon_")
        store = os.path.join(self.tmp.name, "store")
        cmd = [ARGS.daemon, "--listen", "127.0.0.1:0", "--store", store, "--metrics-listen", ""]
        if config:
            path = os.path.join(self.tmp.name, "surfgrindd.toml")
            with open(path, "w") as f:
                f.write(config)
            cmd += ["--config", path]
        self.log_path = os.path.join(self.tmp.name, "daemon.log")
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen([*cmd, *extra], stdout=subprocess.PIPE, stderr=self.log,
                                     text=True)
        line = [None]

        def read_port_line():
            line[0] = self.proc.stdout.readline()

        reader = threading.Thread(target=read_port_line, daemon=True)
        reader.start()
        reader.join(60)
        m = re.match(r"surfgrindd: listening on port (\d+)", line[0] or "")
        if not m:
            self.stop()
            with open(self.log_path) as f:
                raise RuntimeError(f"surfgrindd did not start: {line[0]!r}\n{f.read()}")
        self.port = int(m.group(1))
        self.address = f"127.0.0.1:{self.port}"

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self.log.close()
        self.tmp.cleanup()


DAEMON = None
WORK = None
_MAIN = {}


def setUpModule():
    global DAEMON, WORK
    WORK = tempfile.TemporaryDirectory(prefix="surfgrind_client_")
    DAEMON = Daemon()


def tearDownModule():
    DAEMON.stop()
    WORK.cleanup()


def example(name):
    return os.path.join(ARGS.source, "examples", name)


def load_example(name):
    with open(example(name)) as f:
        return json.load(f)


def write_job(job, name):
    path = os.path.join(WORK.name, name)
    with open(path, "w") as f:
        f.write(job if isinstance(job, str) else json.dumps(job, indent=1))
    return path


def offline_result():
    """The verdict and model of examples/plate_pass.json simulated in process, without the
    daemon: the independent truth for the daemon's verdict."""
    if "offline" not in _MAIN:
        out = os.path.join(WORK.name, "offline")
        res = subprocess.run([ARGS.cli, "simulate", example("plate_pass.json"), "--out", out,
                              "--json"], capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        _MAIN["offline"] = json.loads(res.stdout)
    return _MAIN["offline"]


def main_job():
    """examples/plate_pass.json submitted once with --wait --json: (exit code, JSON lines)."""
    if "job" not in _MAIN:
        res = run_cli("submit", example("plate_pass.json"), "--wait", "--json", timeout=600)
        lines = json_lines(res.stdout)
        _MAIN["job"] = (res, lines)
    return _MAIN["job"]


def main_downloads():
    """`result --out` of the main job: (exit code, folder)."""
    if "out" not in _MAIN:
        res, lines = main_job()
        job_id = lines[0]["jobId"]
        out = os.path.join(WORK.name, "result")
        r = run_cli("result", job_id, "--out", out)
        _MAIN["out"] = (r, out)
    return _MAIN["out"]


PLY_TYPES = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h",
             "ushort": "H", "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I",
             "float": "f", "float32": "f", "double": "d", "float64": "d"}


def read_ply(path):
    """A binary little-endian PLY of one vertex element: (header lines, list of dicts)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply", header[0]
    assert "format binary_little_endian 1.0" in header, header
    count, names, fmt = None, [], "<"
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            count = int(parts[2])
        elif parts and parts[0] == "property" and count is not None:
            assert parts[1] != "list", "the surfel PLY has no list properties"
            fmt += PLY_TYPES[parts[1]]
            names.append(parts[2])
    size = struct.calcsize(fmt)
    assert len(data) - end == count * size, (len(data) - end, count, size)
    rows = [dict(zip(names, v)) for v in struct.iter_unpack(fmt, data[end:])]
    return header, rows


CLASS_OF_CLS = {0: "OK", 1: "UNDERCUT", 2: "GOUGE", 3: "NO_STOCK"}


class SubmitAndResult(unittest.TestCase):
    def test_submit_wait_exits_by_the_verdict_of_the_offline_simulation(self):
        offline = offline_result()
        res, lines = main_job()
        expected = EXIT["ok"] if offline["verdict"] == "PASS" else EXIT["rejected"]
        self.assertEqual(res.returncode, expected, res.stderr)
        submitted, final = lines[0], lines[-1]
        self.assertRegex(submitted["jobId"], r"^j-[0-9a-f]{16}$")
        self.assertRegex(submitted["programSha256"], r"^[0-9a-f]{64}$")
        self.assertEqual(final["job"]["jobId"], submitted["jobId"])
        self.assertEqual(final["job"]["state"], "SUCCEEDED")
        self.assertEqual(final["result"]["verdict"], offline["verdict"])
        self.assertEqual(final["job"]["programSha256"], submitted["programSha256"])
        # Same job, same model: the daemon samples the plate as the offline run does.
        self.assertEqual(final["result"]["model"]["surfelCount"],
                         offline["model"]["surfelCount"])
        self.assertAlmostEqual(final["result"]["removedVolumeMm3"], offline["removedVolumeMm3"],
                               delta=1e-6 * max(1.0, offline["removedVolumeMm3"]))

    def test_human_submit_prints_the_job_id_and_the_program_sha256(self):
        res = run_cli("submit", example("plate_pass.json"), "--idempotency-key", "human-1")
        self.assertEqual(res.returncode, 0, res.stderr)
        job_id = re.search(r"^job\s+(j-[0-9a-f]{16})", res.stdout, re.M)
        sha = re.search(r"^sha256\s+([0-9a-f]{64})", res.stdout, re.M)
        self.assertTrue(job_id and sha, res.stdout)
        # The same key and request return the same job (the daemon's idempotency).
        again = run_cli("submit", example("plate_pass.json"), "--idempotency-key", "human-1",
                        "--json")
        self.assertEqual(again.returncode, 0, again.stderr)
        first = json_lines(again.stdout)[0]
        self.assertEqual(first["jobId"], job_id.group(1))
        self.assertTrue(first["existing"])
        self.assertEqual(first["programSha256"], sha.group(1))

    def test_result_out_downloads_a_png_and_a_ply_of_the_model_size(self):
        res, lines = main_job()
        r, out = main_downloads()
        self.assertEqual(r.returncode, res.returncode, r.stderr)  # exit by the same verdict
        with open(os.path.join(out, "error_map.png"), "rb") as f:
            png = f.read()
        self.assertEqual(png[:8], PNG_SIGNATURE)
        self.assertEqual(png[12:16], b"IHDR")
        with open(os.path.join(out, "result.json")) as f:
            result = json.load(f)
        header, rows = read_ply(os.path.join(out, "surfels.ply"))
        count = int(next(l for l in header if l.startswith("element vertex")).split()[2])
        self.assertEqual(count, int(result["model"]["surfelCount"]))
        self.assertEqual(len(rows), count)
        for name in ("x", "y", "z", "d", "cls"):
            self.assertIn(f" {name}", " ".join(header))
        self.assertEqual(result["verdict"], lines[-1]["result"]["verdict"])
        self.assertIn("verdict", r.stdout)

    def test_watch_of_a_finished_job_reports_its_final_state_and_verdict(self):
        res, lines = main_job()
        job_id, verdict = lines[0]["jobId"], lines[-1]["result"]["verdict"]
        w = run_cli("watch", job_id)
        self.assertEqual(w.returncode, 0, w.stderr)
        self.assertIn(f"job {job_id} SUCCEEDED, verdict {verdict}", w.stdout)
        wj = run_cli("watch", job_id, "--json")
        self.assertEqual(wj.returncode, 0, wj.stderr)
        snaps = json_lines(wj.stdout)
        self.assertEqual(snaps[-1]["state"], "SUCCEEDED")
        self.assertEqual(snaps[-1]["pointsDone"], snaps[-1]["pointsTotal"])

    def test_submit_watch_streams_progress_lines_that_only_grow(self):
        res = run_cli("submit", example("plate_pass.json"), "--idempotency-key", "watched",
                      "--watch", "--json", "--interval-ms", "10", timeout=600)
        self.assertEqual(res.returncode, 0, res.stderr)
        lines = json_lines(res.stdout)
        snaps = lines[1:]
        self.assertTrue(snaps, res.stdout)
        done = [int(s["pointsDone"]) for s in snaps]
        self.assertEqual(done, sorted(done))
        self.assertEqual(snaps[-1]["state"], "SUCCEEDED")
        self.assertEqual(snaps[-1]["pointsDone"], snaps[-1]["pointsTotal"])
        # Without --json and with stderr not a terminal: one line per snapshot on stderr.
        human = run_cli("submit", example("plate_pass.json"), "--idempotency-key", "watched-2",
                        "--watch", timeout=600)
        self.assertEqual(human.returncode, 0, human.stderr)
        progress = [l for l in human.stderr.splitlines() if re.search(r"\d+/\d+ points", l)]
        self.assertTrue(progress, human.stderr)
        self.assertNotIn("\r", human.stderr)
        self.assertRegex(human.stdout, r"job j-[0-9a-f]{16} SUCCEEDED, verdict (PASS|REJECTED)")


class PassAndCancel(unittest.TestCase):
    def test_a_passing_job_exits_0_and_its_program_is_released_by_its_sha256(self):
        # A band wide enough for the 0.2 mm allowance: the offline simulation says the verdict.
        job = load_example("plate_pass.json")
        job["tolerance"] = {"lowerMm": -0.5, "upperMm": 0.5}
        path = write_job(job, "wide_band.json")
        off = subprocess.run([ARGS.cli, "simulate", path, "--out",
                              os.path.join(WORK.name, "wide_offline"), "--json"],
                             capture_output=True, text=True, timeout=600)
        self.assertEqual(off.returncode, 0, off.stderr)
        self.assertEqual(json.loads(off.stdout)["verdict"], "PASS")
        res = run_cli("submit", path, "--wait", "--json", timeout=600)
        self.assertEqual(res.returncode, EXIT["ok"], res.stderr)
        lines = json_lines(res.stdout)
        job_id, sha = lines[0]["jobId"], lines[0]["programSha256"]
        self.assertEqual(lines[-1]["result"]["verdict"], "PASS")
        self.assertEqual(run_cli("result", job_id).returncode, EXIT["ok"])
        wrong = run_cli("release", job_id, "--sha256", "0" * 64)
        self.assertEqual(wrong.returncode, EXIT["precondition"], wrong.stderr)
        self.assertIn("programSha256", wrong.stderr)
        ok = run_cli("release", job_id, "--sha256", sha, "--json")
        self.assertEqual(ok.returncode, 0, ok.stderr)
        released = json.loads(ok.stdout)
        audit = json.loads(run_cli("release", "--audit", job_id, "--json").stdout)["entries"]
        mine = [e for e in audit if e["outcome"] == "released"]
        self.assertEqual([int(e["seq"]) for e in mine], [int(released["auditSeq"])])
        self.assertEqual(mine[0]["programSha256"], sha)
        shown = json.loads(run_cli("jobs", "show", job_id, "--json").stdout)
        self.assertTrue(shown["released"])

    def test_a_job_cancelled_while_submit_waits_exits_7(self):
        # Many passes over the plate: tens of thousands of contact points, far longer than it
        # takes to cancel it.
        job = load_example("plate_pass.json")
        a, b = job["program"]["paths"][0]["points"]
        job["program"]["paths"][0]["points"] = [a, b] * 100
        path = write_job(job, "long.json")
        e = dict(os.environ, SURFGRIND_SERVER=DAEMON.address)
        waiter = subprocess.Popen([ARGS.cli, "submit", path, "--wait", "--json"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=e)
        try:
            first = json.loads(waiter.stdout.readline())
            job_id = first["jobId"]
            c = run_cli("jobs", "cancel", job_id)
            self.assertEqual(c.returncode, 0, c.stderr)
            out, err = waiter.communicate(timeout=300)
        finally:
            if waiter.poll() is None:
                waiter.kill()
                waiter.communicate()
        self.assertEqual(waiter.returncode, EXIT["rejected"], err)
        final = json_lines(out)[-1]
        self.assertEqual(final["job"]["state"], "CANCELLED")
        self.assertLess(int(final["job"]["pointsDone"]), int(final["job"]["pointsTotal"]))
        r = run_cli("result", job_id, "--out", os.path.join(WORK.name, "cancelled"))
        self.assertEqual(r.returncode, EXIT["rejected"], r.stderr)
        self.assertIn("CANCELLED", r.stdout)
        w = run_cli("watch", job_id)
        self.assertIn(f"job {job_id} CANCELLED", w.stdout)


class Queries(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        res, lines = main_job()
        cls.job_id = lines[0]["jobId"]
        r, out = main_downloads()
        assert r.returncode in (0, 7), r.stderr
        cls.header, cls.rows = read_ply(os.path.join(out, "surfels.ply"))

    def nearest(self, p):
        best, best_d2 = None, math.inf
        for k, r in enumerate(self.rows):
            if not math.isfinite(r["d"]):
                continue
            d2 = (r["x"] - p[0]) ** 2 + (r["y"] - p[1]) ** 2 + (r["z"] - p[2]) ** 2
            if d2 < best_d2:
                best, best_d2 = k, d2
        return best, math.sqrt(best_d2)

    def test_error_at_points_agrees_with_the_nearest_surfel_of_the_downloaded_ply(self):
        # One point in the ground track (y = 25, x in 20..80) and one far from it; both off the
        # 0.25 mm grid, so no two surfels are equally near.
        points = [(50.03, 25.07, 0.05), (5.11, 44.13, 0.2)]
        args = []
        for p in points:
            args += ["--at", ",".join(str(c) for c in p)]
        res = run_cli("query", self.job_id, *args, "--json")
        self.assertEqual(res.returncode, 0, res.stderr)
        answer = json.loads(res.stdout)
        self.assertEqual(len(answer["points"]), len(points))
        for p, e in zip(points, answer["points"]):
            k, dist = self.nearest(p)
            row = self.rows[k]
            self.assertEqual(e["errorClass"], CLASS_OF_CLS[row["cls"]], (p, row))
            self.assertAlmostEqual(e["errorMm"], row["d"], delta=1e-6)
            self.assertAlmostEqual(e["distanceMm"], dist, delta=1e-4)
            self.assertAlmostEqual(e["surfelMm"]["x"], row["x"], delta=1e-4)
            self.assertAlmostEqual(e["surfelMm"]["y"], row["y"], delta=1e-4)
        # Far from the pass the 0.2 mm allowance is left: undercut, in the plate's own terms.
        self.assertEqual(answer["points"][1]["errorClass"], "UNDERCUT")
        self.assertAlmostEqual(answer["points"][1]["errorMm"], 0.2, delta=1e-4)
        human = run_cli("query", self.job_id, *args)
        self.assertEqual(human.returncode, 0, human.stderr)
        self.assertIn("UNDERCUT", human.stdout)
        self.assertNotIn("FAR", human.stdout)
        # 10 mm above the plate: the nearest surfel's error is not the error there, and the
        # human answer says so (the JSON carries distanceMm).
        far = run_cli("query", self.job_id, "--at", "50.03,25.07,10.2")
        self.assertEqual(far.returncode, 0, far.stderr)
        self.assertIn("FAR: no surfel within 1 mm", far.stdout)

    def test_statistics_count_the_surfels_and_classes_of_the_ply(self):
        res = run_cli("query", self.job_id, "--stats", "--bins", "20", "--json")
        self.assertEqual(res.returncode, 0, res.stderr)
        s = json.loads(res.stdout)
        self.assertEqual(int(s["surfels"]), len(self.rows))
        counts = {c: sum(1 for r in self.rows if r["cls"] == c) for c in range(4)}
        self.assertEqual(int(s["classes"]["okCount"]), counts[0])
        self.assertEqual(int(s["classes"]["undercutCount"]), counts[1])
        self.assertEqual(int(s["classes"]["gougeCount"]), counts[2])
        self.assertEqual(len(s["histogram"]["counts"]), 20)
        self.assertEqual(sum(int(c) for c in s["histogram"]["counts"]),
                         counts[0] + counts[1] + counts[2])
        # A box around part of the plate: the surfels whose predicted position is inside.
        box = (10.1, 10.1, -1.0, 30.1, 40.1, 1.0)
        inside = sum(1 for r in self.rows if box[0] <= r["x"] <= box[3]
                     and box[1] <= r["y"] <= box[4] and box[2] <= r["z"] <= box[5])
        res = run_cli("query", self.job_id, "--stats", "--box", ",".join(map(str, box)),
                      "--json")
        self.assertEqual(res.returncode, 0, res.stderr)
        self.assertEqual(int(json.loads(res.stdout)["surfels"]), inside)
        human = run_cli("query", self.job_id, "--stats")
        self.assertEqual(human.returncode, 0, human.stderr)
        self.assertIn("histogram", human.stdout)
        self.assertIn("#", human.stdout)

    def test_problem_regions_are_the_results_regions(self):
        r, out = main_downloads()
        with open(os.path.join(out, "result.json")) as f:
            expected = json.load(f).get("problemRegions", [])
        res = run_cli("query", self.job_id, "--regions", "--json")
        self.assertEqual(res.returncode, 0, res.stderr)
        got = json.loads(res.stdout).get("regions", [])
        self.assertEqual(len(got), len(expected))
        for a, b in zip(got, expected):
            self.assertEqual(a["kind"], b["kind"])
            self.assertAlmostEqual(a["areaMm2"], b["areaMm2"], places=9)


class JobsAndErrors(unittest.TestCase):
    def test_jobs_lists_the_submitted_job(self):
        res, lines = main_job()
        job_id = lines[0]["jobId"]
        table = run_cli("jobs")
        self.assertEqual(table.returncode, 0, table.stderr)
        row = next(l for l in table.stdout.splitlines() if l.startswith(job_id))
        self.assertIn("SUCCEEDED", row)
        self.assertIn("plate-pass", row)
        listed = run_cli("jobs", "--state", "succeeded", "--json")
        self.assertEqual(listed.returncode, 0, listed.stderr)
        jobs = json.loads(listed.stdout)["jobs"]
        self.assertIn(job_id, [j["jobId"] for j in jobs])
        self.assertTrue(all(j["state"] == "SUCCEEDED" for j in jobs))
        paged = run_cli("jobs", "--limit", "1", "--json")
        self.assertEqual(len(json.loads(paged.stdout)["jobs"]), 1)

    def test_cancel_of_a_finished_job_is_idempotent(self):
        res, lines = main_job()
        job_id = lines[0]["jobId"]
        for _ in range(2):
            c = run_cli("jobs", "cancel", job_id)
            self.assertEqual(c.returncode, 0, c.stderr)
            self.assertIn("already finished", c.stdout)
        shown = run_cli("jobs", "show", job_id, "--json")
        self.assertEqual(shown.returncode, 0, shown.stderr)
        self.assertEqual(json.loads(shown.stdout)["state"], "SUCCEEDED")

    def test_unknown_job_id_exits_4(self):
        for args in (["result", "j-0000000000000000"], ["watch", "j-0000000000000000"],
                     ["jobs", "show", "j-0000000000000000"],
                     ["query", "j-0000000000000000", "--regions"]):
            res = run_cli(*args)
            self.assertEqual(res.returncode, EXIT["not_found"], (args, res.stderr))
            self.assertRegex(res.stderr, r"^surfgrind: error: .+ \[NOT_FOUND\]$")

    def test_malformed_jobs_exit_3_naming_the_field(self):
        job = load_example("plate_pass.json")
        job["program"]["paths"][0]["points"][1]["orientation"] = {"w": 0.2, "x": 0, "y": 0,
                                                                    "z": 0}
        res = run_cli("submit", write_job(job, "bad_quaternion.json"))
        self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
        self.assertIn("program.paths[0].points[1]", res.stderr)
        self.assertTrue(res.stderr.rstrip().endswith("[INVALID_ARGUMENT]"), res.stderr)
        job = load_example("plate_pass.json")
        job["programm"] = job.pop("program")
        res = run_cli("submit", write_job(job, "misspelt.json"))
        self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
        self.assertIn("programm", res.stderr)
        res = run_cli("submit", write_job("{ not json", "garbage.json"))
        self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)

    def test_release_of_a_rejected_job_exits_6_and_is_audited(self):
        res, lines = main_job()
        if lines[-1]["result"]["verdict"] != "REJECTED":
            self.skipTest("the example passed; this checks a rejected job")
        job_id, sha = lines[0]["jobId"], lines[0]["programSha256"]
        r = run_cli("release", job_id, "--sha256", sha)
        self.assertEqual(r.returncode, EXIT["precondition"], r.stderr)
        self.assertIn("[FAILED_PRECONDITION]", r.stderr)
        self.assertIn("REJECTED", r.stderr)
        audit = run_cli("release", "--audit", job_id, "--json")
        self.assertEqual(audit.returncode, 0, audit.stderr)
        entries = json.loads(audit.stdout)["entries"]
        self.assertTrue(any(e["outcome"] == "refused" and e["jobId"] == job_id for e in entries))
        link = run_cli("release", "--link-status", "--json")
        self.assertEqual(link.returncode, 0, link.stderr)
        self.assertIn(json.loads(link.stdout)["state"],
                      ("unconfigured", "monitoring", "armed", "fault"))

    def test_an_unreachable_daemon_exits_8(self):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        # Nothing listens on the port once the socket is closed.
        res = run_cli("jobs", server=f"127.0.0.1:{port}")
        self.assertEqual(res.returncode, EXIT["unavailable"], res.stderr)
        self.assertIn("[UNAVAILABLE]", res.stderr)

    def test_bad_flags_exit_2(self):
        for args in (["query", "j-1", "--at", "1,2"], ["query", "j-1"],
                     ["release", "j-1"], ["submit", example("plate_pass.json"), "--cell", "@3"]):
            res = run_cli(*args)
            self.assertEqual(res.returncode, EXIT["usage"], (args, res.stderr))

    def test_help_footer_lists_the_exit_codes(self):
        res = run_cli("--help")
        self.assertEqual(res.returncode, 0)
        for code, word in ((7, "REJECTED"), (8, "UNAVAILABLE"), (9, "UNAUTHENTICATED"),
                           (10, "FAILED"), (6, "FAILED_PRECONDITION")):
            self.assertRegex(res.stdout, rf"\n  {code} +.*{word}")


class CellsAndWorkpieces(unittest.TestCase):
    def test_a_stored_cell_round_trips_and_serves_a_submission(self):
        put = run_cli("cells", "put", "plate-cell", example("plate_pass.json"), "--json")
        self.assertEqual(put.returncode, 0, put.stderr)
        version = json.loads(put.stdout)["version"]
        got = run_cli("cells", "get", "plate-cell", "--json")
        self.assertEqual(got.returncode, 0, got.stderr)
        cell = json.loads(got.stdout)["cell"]
        expected = load_example("plate_pass.json")["cell"]
        self.assertEqual(cell["wheel"]["radiusMm"], expected["wheel"]["radiusMm"])
        self.assertEqual(cell["belt"]["speedMPerS"], expected["belt"]["speedMPerS"])
        # A file holding only the cell stores the same settings: no new version.
        bare = write_job(expected, "cell.json")
        again = run_cli("cells", "put", "plate-cell", bare, "--json")
        self.assertEqual(again.returncode, 0, again.stderr)
        self.assertEqual(json.loads(again.stdout)["version"], version)
        listed = run_cli("cells", "list", "--json")
        self.assertIn("plate-cell", [c["name"] for c in json.loads(listed.stdout)["cells"]])
        sub = run_cli("submit", example("plate_pass.json"), "--cell", f"plate-cell@{version}",
                      "--json")
        self.assertEqual(sub.returncode, 0, sub.stderr)
        job = json_lines(sub.stdout)[0]["job"]
        self.assertEqual(job["cellName"], "plate-cell")
        self.assertEqual(job["cellVersion"], version)
        missing = run_cli("cells", "get", "no-such-cell")
        self.assertEqual(missing.returncode, EXIT["not_found"], missing.stderr)

    def test_a_cell_file_that_cannot_be_read_or_is_loose_json_is_named(self):
        # A folder is not a missing file: exit 3 with the reason, as for job files.
        folder = tempfile.mkdtemp()
        res = run_cli("cells", "put", "c", folder)
        self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
        self.assertIn("is a directory", res.stderr)
        missing = run_cli("cells", "put", "c", os.path.join(folder, "none.json"))
        self.assertEqual(missing.returncode, EXIT["not_found"], missing.stderr)
        self.assertIn("no such file", missing.stderr)
        # A bare cell with a trailing comma on its first line: the position is in the file's own
        # lines and columns (the comma is column 28 of line 1).
        loose = os.path.join(folder, "loose.json")
        with open(loose, "w") as f:
            f.write('{ "belt": {"speedMPerS": 20,}, "wheel": {"radiusMm": 50} }\n')
        res = run_cli("cells", "put", "c", loose)
        self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
        self.assertIn(loose + ":1:28:", res.stderr)
        self.assertIn("trailing comma", res.stderr)

    def test_plc_programs_are_stored_listed_shown_and_deleted(self):
        put = run_cli("plc", "put", "41", example("plate_pass.json"), "--json")
        self.assertEqual(put.returncode, 0, put.stderr)
        stored = json_lines(put.stdout)[0]
        self.assertEqual(stored["number"], 41)
        self.assertEqual(len(stored["programSha256"]), 64)
        listed = run_cli("plc", "list")
        self.assertEqual(listed.returncode, 0, listed.stderr)
        self.assertTrue(any(line.split()[0] == "41" for line in listed.stdout.splitlines()[1:]),
                        "expected program 41 in the listing:\n" + listed.stdout)
        got = run_cli("plc", "get", "41")
        self.assertEqual(got.returncode, 0, got.stderr)
        expected = load_example("plate_pass.json")
        submit = json.loads(got.stdout)["submit"]
        self.assertEqual(len(submit["program"]["paths"][0]["points"]),
                         len(expected["program"]["paths"][0]["points"]))
        bad = load_example("plate_pass.json")
        bad["program"]["paths"][0]["points"][0]["feedMmPerS"] = -5
        refused = run_cli("plc", "put", "42", write_job(bad, "bad_plc.json"))
        self.assertEqual(refused.returncode, EXIT["invalid"], refused.stderr)
        self.assertIn("submit.program.paths[0].points[0]", refused.stderr)
        self.assertEqual(run_cli("plc", "put", "0", example("plate_pass.json")).returncode,
                         EXIT["usage"])
        deleted = run_cli("plc", "delete", "41")
        self.assertEqual(deleted.returncode, 0, deleted.stderr)
        self.assertIn("deleted", deleted.stdout)
        self.assertEqual(run_cli("plc", "get", "41").returncode, EXIT["not_found"])

    def test_fixtures_naming_files_cannot_be_sent(self):
        job = load_example("plate_pass.json")
        job["cell"]["fixtures"] = [{"name": "clamp", "meshFile": "clamp.stl"}]
        path = write_job(job, "fixture.json")
        for args in (["submit", path], ["cells", "put", "with-fixture", path]):
            res = run_cli(*args)
            self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
            self.assertIn("cell.fixtures[0].meshFile", res.stderr)
            self.assertIn("fixtures cannot be uploaded yet", res.stderr)

    def test_a_bad_step_upload_is_refused_naming_the_file_and_nothing_is_stored(self):
        # The faucet's STEP cut in half, and an empty one: refused at upload (exit 3), with the
        # user's file name and OpenCASCADE's reason, not stored, so no job can fail on it later.
        with open(example("faucet.step"), "rb") as f:
            whole = f.read()
        before = json.loads(run_cli("workpieces", "list", "--json").stdout).get("workpieces", [])
        for name, content, reason in (("half.step", whole[: len(whole) // 2], "OpenCASCADE"),
                                      ("empty.step", b"", "is empty (0 bytes)")):
            with open(os.path.join(WORK.name, name), "wb") as f:
                f.write(content)
            job = load_example("plate_pass.json")
            job["workpiece"]["design"] = {"stepFile": name}
            path = write_job(job, name + ".json")
            res = run_cli("workpieces", "upload", path)
            self.assertEqual(res.returncode, EXIT["invalid"], res.stderr)
            self.assertIn(name, res.stderr)
            self.assertIn(reason, res.stderr)
        after = json.loads(run_cli("workpieces", "list", "--json").stdout).get("workpieces", [])
        self.assertEqual(len(after), len(before))

    def test_a_stock_mesh_is_uploaded_once_and_the_job_runs_on_it(self):
        # The stock: a flat plate 0.2 mm above the design, larger than it, as a binary STL.
        stl = os.path.join(WORK.name, "stock.STL")
        tris = [((-5, -5, 0.2), (105, -5, 0.2), (105, 55, 0.2)),
                ((-5, -5, 0.2), (105, 55, 0.2), (-5, 55, 0.2))]
        with open(stl, "wb") as f:
            f.write(b"binary stock written by the test".ljust(80, b" "))
            f.write(struct.pack("<I", len(tris)))
            for t in tris:
                f.write(struct.pack("<3f", 0, 0, 1))
                for v in t:
                    f.write(struct.pack("<3f", *v))
                f.write(b"\0\0")
        job = load_example("plate_pass.json")
        job["workpiece"]["stock"] = {"meshFile": "stock.STL"}
        job["workpiece"]["sampling"] = {"spacingMm": 1.0}
        path = write_job(job, "mesh_job.json")
        up = run_cli("workpieces", "upload", path, "--json")
        self.assertEqual(up.returncode, 0, up.stderr)
        first = json.loads(up.stdout)
        self.assertEqual(int(first["stockMeshBytes"]), os.path.getsize(stl))
        self.assertEqual(int(first["stepBytes"]), 0)
        again = json.loads(run_cli("workpieces", "upload", path, "--json").stdout)
        self.assertEqual(again["workpieceId"], first["workpieceId"])
        self.assertTrue(again["existing"])
        info = run_cli("workpieces", "get", first["workpieceId"], "--json")
        self.assertEqual(info.returncode, 0, info.stderr)
        self.assertIn("stl", json.loads(info.stdout)["stock"])
        listed = json.loads(run_cli("workpieces", "list", "--json").stdout)
        self.assertIn(first["workpieceId"], [w["workpieceId"] for w in listed["workpieces"]])
        sub = run_cli("submit", path, "--wait", "--json", timeout=600)
        lines = json_lines(sub.stdout)
        self.assertEqual(lines[0]["job"]["workpieceId"], first["workpieceId"])
        self.assertEqual(lines[-1]["job"]["state"], "SUCCEEDED", sub.stderr)
        self.assertEqual(sub.returncode, EXIT["ok"] if lines[-1]["result"]["verdict"] == "PASS"
                         else EXIT["rejected"])
        # With the offline simulation of the same job as the truth for the verdict.
        out = os.path.join(WORK.name, "mesh_offline")
        off = subprocess.run([ARGS.cli, "simulate", path, "--out", out, "--json"],
                             capture_output=True, text=True, timeout=600)
        self.assertEqual(off.returncode, 0, off.stderr)
        self.assertEqual(lines[-1]["result"]["verdict"], json.loads(off.stdout)["verdict"])
        unknown = run_cli("workpieces", "get", "0" * 64)
        self.assertEqual(unknown.returncode, EXIT["not_found"], unknown.stderr)

    def test_a_missing_stock_mesh_exits_4_naming_the_field(self):
        job = load_example("plate_pass.json")
        job["workpiece"]["stock"] = {"meshFile": "missing.stl"}
        res = run_cli("submit", write_job(job, "missing_mesh.json"))
        self.assertEqual(res.returncode, EXIT["not_found"], res.stderr)
        self.assertIn("workpiece.stock.meshFile", res.stderr)


class Tokens(unittest.TestCase):
    """A second daemon with tokens: no token or an unknown one is UNAUTHENTICATED, the wrong
    role PERMISSION_DENIED; both exit 9."""

    @classmethod
    def setUpClass(cls):
        cls.viewer, cls.operator = "viewer-secret-0123456789", "operator-secret-0123456789"
        cls.daemon = Daemon(config=(
            "[[auth.tokens]]\nname = \"v\"\nrole = \"viewer\"\n"
            f"token = \"{cls.viewer}\"\n"
            "[[auth.tokens]]\nname = \"op\"\nrole = \"operator\"\n"
            f"token = \"{cls.operator}\"\n"))

    @classmethod
    def tearDownClass(cls):
        cls.daemon.stop()

    def test_tokens_and_roles(self):
        server = self.daemon.address
        res = run_cli("jobs", server=server)
        self.assertEqual(res.returncode, EXIT["auth"], res.stderr)
        self.assertIn("[UNAUTHENTICATED]", res.stderr)
        res = run_cli("jobs", "--token", "not-a-token-0123456789", server=server)
        self.assertEqual(res.returncode, EXIT["auth"], res.stderr)
        res = run_cli("jobs", server=server, env={"SURFGRIND_TOKEN": self.viewer})
        self.assertEqual(res.returncode, 0, res.stderr)
        res = run_cli("submit", example("plate_pass.json"), "--token", self.viewer, server=server)
        self.assertEqual(res.returncode, EXIT["auth"], res.stderr)
        self.assertIn("[PERMISSION_DENIED]", res.stderr)
        res = run_cli("submit", example("plate_pass.json"), "--token", self.operator,
                      server=server, env={"SURFGRIND_TOKEN": self.viewer})
        self.assertEqual(res.returncode, 0, res.stderr)  # the flag wins over the environment


@unittest.skipUnless(shutil.which("openssl"), "needs the openssl command to make a certificate")
class Tls(unittest.TestCase):
    def test_tls_with_the_servers_ca(self):
        d = tempfile.mkdtemp(prefix="surfgrind_tls_", dir=WORK.name)
        key, cert = os.path.join(d, "key.pem"), os.path.join(d, "cert.pem")
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout",
                        key, "-out", cert, "-days", "1", "-subj", "/CN=localhost", "-addext",
                        "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                       check=True, capture_output=True)
        daemon = Daemon(config=f"[tls]\ncert_file = \"{cert}\"\nkey_file = \"{key}\"\n")
        try:
            server = f"localhost:{daemon.port}"
            res = run_cli("jobs", "--tls-ca", cert, server=server)
            self.assertEqual(res.returncode, 0, res.stderr)
            plain = run_cli("jobs", "--timeout-s", "5", server=server)
            self.assertEqual(plain.returncode, EXIT["unavailable"], plain.stderr)
        finally:
            daemon.stop()

    def test_mtls_needs_a_client_certificate_from_the_configured_ca(self):
        d = tempfile.mkdtemp(prefix="surfgrind_mtls_", dir=WORK.name)

        def self_signed(name, cn, san=None):
            key, cert = os.path.join(d, name + ".key"), os.path.join(d, name + ".pem")
            cmd = ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key,
                   "-out", cert, "-days", "1", "-subj", "/CN=" + cn]
            if san:
                cmd += ["-addext", "subjectAltName=" + san]
            subprocess.run(cmd, check=True, capture_output=True)
            return key, cert

        server_key, server_cert = self_signed("server", "localhost",
                                              "DNS:localhost,IP:127.0.0.1")
        plc_key, plc_cert = self_signed("plc", "cell7-plc")  # the clients' CA is its own cert
        other_key, other_cert = self_signed("other", "stranger")
        daemon = Daemon(config=f"[tls]\ncert_file = \"{server_cert}\"\n"
                               f"key_file = \"{server_key}\"\n"
                               f"client_ca_file = \"{plc_cert}\"\n")
        try:
            server = f"localhost:{daemon.port}"
            ok = run_cli("jobs", "--tls-ca", server_cert, "--tls-cert", plc_cert, "--tls-key",
                         plc_key, server=server)
            self.assertEqual(ok.returncode, 0, "expected the CA's client certificate to pass: "
                             + ok.stderr)
            bare = run_cli("jobs", "--tls-ca", server_cert, "--timeout-s", "5", server=server)
            self.assertEqual(bare.returncode, EXIT["unavailable"],
                             "expected a client without a certificate to be refused: "
                             + bare.stderr)
            stranger = run_cli("jobs", "--tls-ca", server_cert, "--tls-cert", other_cert,
                               "--tls-key", other_key, "--timeout-s", "5", server=server)
            self.assertEqual(stranger.returncode, EXIT["unavailable"],
                             "expected a certificate from another CA to be refused: "
                             + stranger.stderr)
        finally:
            daemon.stop()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--cli", required=True)
    parser.add_argument("--daemon", required=True)
    parser.add_argument("--source", required=True)
    ARGS, rest = parser.parse_known_args()
    result = unittest.main(argv=[sys.argv[0], "-v", *rest], exit=False).result
    failed = len(result.failures) + len(result.errors)
    print(f"{result.testsRun - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)
