#!/usr/bin/python3
"""Live mode under faults, end to end: surfgrindd with a cannelloni [cell_link] on 127.0.0.1 and
surfgrind-rig playing a released program to it (as rig_live_test.py does), with the rig's faults.

The job is examples/plate_pass.json shortened to x 20..50 mm (1 mm sampling, WINKLER, the band
widened to +-1 mm): 3 s of program, 751 samples at 250 Hz.

  - kill -9 during live mode: the daemon checkpoints the as-ground record (live.json says
    "running", live.csv, as_ground_d.f32) every second; after SIGKILL and a restart on the same
    store the jobs, results and audit entries are those read before the kill, the checkpoint is
    whole and consistent (sizes, update count, at most ~1 s old), and live mode starts again on
    the job and runs (the killed run's record is kept as live-1.*).
  - dropout: the daemon counts the lost samples as sequence gaps (samples_dropped), within a
    binomial bound of the rate times the samples, and the prediction still removes what the
    job does (each sample's dwell is the time since the last one).
  - latency: a constant transport latency is invisible to the prediction (dwells come from the
    arrival intervals, and the frames carry no send time): the same updates and removal, the
    whole record shifted later by the latency.
  - silence (the cell sends nothing for 0.5 s, a pulled cable): pose_source shows the fault
    while it lasts and "monitoring" again after, a "link" alert fires once, the gap is counted
    in samples_dropped.
  - the heartbeat's fault flag (samples go on): the cell link's state is in pose_source and a
    "link" alert fires, when the daemon hands live mode the cell link's state (skipped, saying
    so, where it does not).

Run: live_faults_test.py --daemon build/.../surfgrindd --rig build/.../surfgrind-rig --source REPO"""
import argparse
import json
import math
import os
import struct
import subprocess
import sys
import threading
import time
import unittest

import daemon_harness as h

RIG = None
RATE_HZ = 250
LEAD_IN_MS = 300  # the rig's default


def read_json(path):
    with open(path) as f:
        return json.load(f)


class Rig:
    """surfgrind-rig as a child process; its stdout lines are read as they come, with the time
    (system clock, ms) each was read."""

    def __init__(self, job_file, rig_port, daemon_port, extra=()):
        self.proc = subprocess.Popen(
            [RIG, "--job", job_file, "--local-address", "127.0.0.1", "--local-port",
             str(rig_port), "--remote", "127.0.0.1:%d" % daemon_port, *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines = []  # (unix ms when read, line)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append((time.time() * 1000.0, line.rstrip("\n")))

    def wait(self, timeout_s=60):
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(5)
        err = self.proc.stderr.read()
        self.proc.stderr.close()
        self.proc.stdout.close()
        return rc, err

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.wait()

    def playing_ms(self):
        for t, line in self.lines:
            if "playing" in line:
                return t
        return None

    def stats(self):
        """The counts of the 'done:' line: {"samples": n, "sent": n, "dropped": n, ...}."""
        for _, line in self.lines:
            if "done:" in line:
                out = {}
                for part in line.split("done:")[1].split(","):
                    n, name = part.split(None, 1)
                    out[name.strip()] = int(n)
                return out
        raise AssertionError("expected the rig's 'done:' line, got %r" % self.lines)


class Watcher:
    """WatchCell in a thread: every state it streams, with the time it came."""

    def __init__(self, live_stub):
        self.states = []
        self.error = None

        def run():
            try:
                for st in live_stub.WatchCell(h.PB.svc.WatchCellRequest(min_interval_ms=10),
                                              timeout=120):
                    self.states.append(st)
            except Exception as e:  # noqa: BLE001 - reported by join()
                self.error = e

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def join(self, timeout_s=30):
        self.thread.join(timeout_s)
        if self.thread.is_alive():
            raise AssertionError("expected WatchCell to end when live mode stopped")


class Cell:
    """One daemon with a cannelloni cell link, the job submitted, passed and released."""

    def __init__(self, test, root, job):
        self.test = test
        self.root = root
        os.makedirs(root, exist_ok=True)
        self.daemon_port = h.free_port()
        self.rig_port = h.free_port(avoid=(self.daemon_port,))
        self.store_dir = os.path.join(root, "store")
        self.config = h.write_config(os.path.join(root, "surfgrindd.toml"), tokens=[], extra=(
            "[cell_link]\n"
            'kind = "cannelloni"\n'
            'local_address = "127.0.0.1"\n'
            "local_port = %d\n"
            'remote_address = "127.0.0.1"\n'
            "remote_port = %d\n" % (self.daemon_port, self.rig_port)))
        self.job = job
        self.d = None
        self.start_daemon()

    def start_daemon(self):
        self.d = h.Daemon(self.store_dir, config_file=self.config).start()
        self.stubs = self.d.stubs()
        self.live = h.PB.grpc.LiveServiceStub(self.d.channel)
        return self.d

    def submit_and_release(self):
        jobs = self.stubs["jobs"]
        sub = jobs.SubmitProgram(h.submit_request(self.job), timeout=30)
        snaps = h.watch_to_end(jobs, sub.job_id, timeout_s=120)
        self.test.assertEqual(snaps[-1].verdict, h.PB.report.PASS,
                              "expected PASS: 0.2 mm of allowance is inside [-1, 1]")
        self.job_id, self.sha = sub.job_id, sub.program_sha256
        self.result = jobs.GetResult(h.PB.svc.GetResultRequest(job_id=sub.job_id),
                                     timeout=30).result
        self.stubs["release"].ReleaseProgram(h.PB.svc.ReleaseProgramRequest(
            job_id=sub.job_id, program_sha256=sub.program_sha256), timeout=30)
        return sub.job_id

    def start_live(self):
        st = self.live.StartLive(h.PB.svc.StartLiveRequest(job_id=self.job_id), timeout=30)
        self.test.assertTrue(st.running)
        return st

    def state(self):
        """The current LiveState: WatchCell's first message."""
        call = self.live.WatchCell(h.PB.svc.WatchCellRequest(), timeout=10)
        try:
            return next(call)
        finally:
            call.cancel()

    def settle(self, timeout_s=5):
        """Waits until the daemon has followed the last datagrams: no new update for 0.3 s."""
        last, since = None, time.monotonic()
        deadline = since + timeout_s
        while time.monotonic() < deadline:
            n = self.state().updates
            if n != last:
                last, since = n, time.monotonic()
            elif time.monotonic() - since > 0.3:
                return
            time.sleep(0.05)

    def as_ground_and_job_d(self):
        """The stored as-ground d (as_ground_d.f32) and the job's final d (GetSurfels' PLY), per
        surfel, mm."""
        with open(self.artefact("as_ground_d.f32"), "rb") as f:
            data = f.read()
        live_d = struct.unpack("<%df" % (len(data) // 4), data)
        ply = b"".join(c.data for c in self.stubs["errors"].GetSurfels(
            h.PB.svc.ArtefactRequest(job_id=self.job_id), timeout=30))
        return live_d, ply_d(ply)

    def stop_live(self):
        return self.live.StopLive(h.PB.svc.StopLiveRequest(), timeout=30)

    def rig(self, *extra):
        return Rig(self.test.job_file, self.rig_port, self.daemon_port, extra)

    def artefact(self, name):
        return os.path.join(self.store_dir, "artefacts", self.job_id, name)

    def play(self, *extra):
        """StartLive, the rig with `extra`, StopLive; returns (final state, streamed, rig)."""
        self.start_live()
        watcher = Watcher(self.live)
        rig = self.rig(*extra)
        rc, err = rig.wait(timeout_s=60)
        self.test.assertEqual(rc, 0, "expected the rig to finish:\n" + err)
        self.settle()
        final = self.stop_live()
        watcher.join()
        self.test.assertIsNone(watcher.error, "expected WatchCell to end cleanly")
        sys.stderr.write("\n  %s: %d updates, %d dropped, alerts %s, volume live/job %.4f; %s"
                         % (self.test.id().split(".")[-1], final.updates, final.samples_dropped,
                            [a.kind for a in final.alerts],
                            final.removed_volume_mm3 / self.result.removed_volume_mm3,
                            rig.lines[-1][1] if rig.lines else "(no rig output)"))
        return final, watcher.states, rig

    def close(self):
        if self.d is not None:
            self.d.stop_quietly()
            self.d = None


_PLY_TYPES = {"float": "f", "float32": "f", "double": "d", "float64": "d", "uchar": "B",
              "uint8": "B", "int": "i", "int32": "i", "uint": "I", "uint32": "I"}


def ply_d(data):
    """The `d` property of every vertex of a binary little-endian PLY (docs: surfels.ply)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise AssertionError("expected a binary little-endian PLY, got %r" % header[:3])
    count, props = 0, []
    for line in header:
        words = line.split()
        if words[:2] == ["element", "vertex"]:
            count = int(words[2])
        elif words and words[0] == "property":
            props.append((words[1], words[2]))
    fmt = "<" + "".join(_PLY_TYPES[t] for t, _ in props)
    size, k = struct.calcsize(fmt), [name for _, name in props].index("d")
    return [struct.unpack_from(fmt, data, end + i * size)[k] for i in range(count)]


def csv_rows(path, length=None):
    """The header and rows of a live.csv; of its first `length` bytes when given (the record a
    live.json vouches for: a crash may leave lines past it)."""
    with open(path, "rb") as f:
        data = f.read()
    if length is not None:
        data = data[:length]
    lines = data.decode().splitlines()
    return lines[0], [line.split(",") for line in lines[1:]]


def finite_pairs(a, b):
    return [(x, y) for x, y in zip(a, b) if not math.isnan(x) and not math.isnan(y)]


def max_removal(job_d):
    """How deep the job grinds: the stock's d (untouched surfels) minus the lowest d, mm."""
    finite = [x for x in job_d if not math.isnan(x)]
    return max(finite) - min(finite)


def max_deviation(live_d, job_d):
    if len(live_d) != len(job_d):
        raise AssertionError("expected as many as-ground surfels as the job's: %d, %d"
                             % (len(live_d), len(job_d)))
    return max(abs(x - y) for x, y in finite_pairs(live_d, job_d))


class LiveFaultsTest(h.ShortJobTestCase):
    tmp_prefix = "surfgrind_live_faults_"

    def setUp(self):
        self.t0 = time.monotonic()
        self.cell = Cell(self, os.path.join(self.tmp.name, self.id().split(".")[-1]), self.job)

    def _failed(self):
        result = getattr(getattr(self, "_outcome", None), "result", None)
        return result is not None and any(t is self for t, _ in result.errors + result.failures)

    def tearDown(self):
        if self._failed() and self.cell.d is not None:
            sys.stderr.write("\nsurfgrindd log:\n" + self.cell.d.log_tail(60))
        self.cell.close()
        sys.stderr.write(" [%.1f s]" % (time.monotonic() - self.t0))

    # --------------------------------------------------------------------------------------
    # a. kill -9 during live mode

    def test_kill9_during_live_mode_loses_nothing_stored(self):
        cell = self.cell
        svc = h.PB.svc
        job_id = cell.submit_and_release()
        release = cell.stubs["release"]
        # A refused release too, so the audit holds both outcomes.
        with self.assertRaises(h.grpc.RpcError):
            release.ReleaseProgram(svc.ReleaseProgramRequest(job_id=job_id,
                                                             program_sha256="0" * 64), timeout=30)
        jobs = cell.stubs["jobs"]
        jobs_before = jobs.ListJobs(svc.ListJobsRequest(), timeout=30)
        result_before = jobs.GetResult(svc.GetResultRequest(job_id=job_id), timeout=30)
        audit_before = release.ListAudit(svc.ListAuditRequest(), timeout=30)
        self.assertEqual([e.outcome for e in audit_before.entries], ["released", "refused"])
        surfels = result_before.result.model.surfel_count
        self.assertGreater(surfels, 0)

        cell.start_live()
        rig = cell.rig()
        # A checkpoint that follows some updates, and the daemon well past it.
        live_json = cell.artefact("live.json")

        def checkpointed():
            try:
                j = read_json(live_json)
            except (OSError, ValueError):
                return None
            return j if j["state"] == "running" and j["updates"] > 0 else None

        first = h.wait_for(checkpointed, 15, "a live.json checkpoint with updates > 0")
        self.assertEqual(first["job_id"], job_id)
        self.assertEqual(first["run"], 1)
        h.wait_for(lambda: cell.state().updates > first["updates"] + 50, 10,
                   "live mode to go on past the checkpoint")
        seen = cell.state()
        killed_ms = time.time() * 1000.0
        cell.d.kill9()
        rig.kill()

        # The checkpoint as the kill left it, read before the daemon opens the store again.
        ckpt = read_json(live_json)
        with open(cell.artefact("as_ground_d.f32"), "rb") as f:
            d_bytes = f.read()
        with open(cell.artefact("live.csv"), "rb") as f:
            csv_bytes = f.read()

        cell.start_daemon()
        svc_jobs, svc_release = cell.stubs["jobs"], cell.stubs["release"]
        jobs_after = svc_jobs.ListJobs(svc.ListJobsRequest(), timeout=30)
        self.assertEqual([j.job_id for j in jobs_after.jobs], [j.job_id for j in jobs_before.jobs])
        for b, a in zip(jobs_before.jobs, jobs_after.jobs):
            for field in ("state", "verdict", "released", "program_sha256", "attempts",
                          "finished_unix_ms"):
                self.assertEqual(getattr(a, field), getattr(b, field), field)
        result_after = svc_jobs.GetResult(svc.GetResultRequest(job_id=job_id), timeout=30)
        self.assertEqual(result_after.SerializeToString(deterministic=True),
                         result_before.SerializeToString(deterministic=True))
        audit_after = svc_release.ListAudit(svc.ListAuditRequest(), timeout=30)
        self.assertEqual(audit_after, audit_before)
        self.assertEqual(h.temp_files_under(cell.store_dir), [],
                         "expected the restarted store to remove interrupted temporaries")

        # The checkpoint: a running record, whole, consistent, and at most ~1 s old.
        self.assertEqual(ckpt["state"], "running")
        self.assertEqual((ckpt["job_id"], ckpt["run"]), (job_id, 1))
        self.assertGreaterEqual(ckpt["updates"], first["updates"])
        self.assertLessEqual(ckpt["updates"], seen.updates + 2 * RATE_HZ)
        self.assertEqual(ckpt["surfels"], surfels)
        self.assertEqual(len(d_bytes), surfels * 4)
        self.assertEqual(ckpt["as_ground_d_f32_bytes"], len(d_bytes))
        # live.csv grows by appending: the checkpoint vouches for its first live_csv_bytes, and
        # the kill may have come after lines were written but before their live.json.
        self.assertGreaterEqual(len(csv_bytes), ckpt["live_csv_bytes"])
        self.assertEqual(csv_bytes[ckpt["live_csv_bytes"] - 1:ckpt["live_csv_bytes"]], b"\n")
        csv_record = csv_bytes[:ckpt["live_csv_bytes"]]
        d = struct.unpack("<%df" % surfels, d_bytes)
        finite = [x for x in d if not math.isnan(x)]
        self.assertGreater(len(finite), surfels // 2)
        self.assertTrue(all(-1.0 < x < 1.0 for x in finite), "d within the stock, mm")
        self.assertLess(min(finite), 0.2 - 1e-4, "expected the checkpoint to show grinding")
        header, rows = csv_rows(cell.artefact("live.csv"), ckpt["live_csv_bytes"])
        self.assertTrue(header.startswith("update,unix_ms,"), header)
        self.assertEqual(len(rows), ckpt["updates"])
        self.assertEqual([int(r[0]) for r in rows], list(range(1, ckpt["updates"] + 1)))
        self.assertTrue(all(len(r) == len(header.split(",")) for r in rows))
        self.assertAlmostEqual(sum(float(r[-1]) for r in rows), ckpt["removed_volume_mm3"],
                               delta=1e-3 * ckpt["removed_volume_mm3"] + 1e-9)
        # At most ~1 s of the record lost: a checkpoint a second, plus one being written and
        # the time a loaded machine takes to sync.
        lost_ms = killed_ms - ckpt["written_unix_ms"]
        sys.stderr.write("\n  kill -9: checkpoint of %d updates, %.0f ms before the kill (%d seen)"
                         % (ckpt["updates"], lost_ms, seen.updates))
        self.assertLess(lost_ms, 2500)
        self.assertGreaterEqual(int(rows[-1][1]), ckpt["started_unix_ms"])

        # Live mode starts again on the job and runs; the killed run's record is kept.
        final, _, rig = cell.play()
        self.assertFalse(final.running)
        self.assertGreater(final.updates, 100)
        after = read_json(live_json)
        self.assertEqual((after["state"], after["run"], after["updates"]),
                         ("complete", 2, final.updates))
        self.assertEqual(read_json(cell.artefact("live-1.json")), ckpt)
        with open(cell.artefact("as_ground_d-1.f32"), "rb") as f:
            self.assertEqual(f.read(), d_bytes)
        with open(cell.artefact("live-1.csv"), "rb") as f:
            self.assertEqual(f.read(), csv_record, "the kept record leaves off a torn tail")
        _, rows2 = csv_rows(cell.artefact("live.csv"))
        self.assertEqual(len(rows2), final.updates)

    # --------------------------------------------------------------------------------------
    # b. dropout

    def test_dropout_is_counted_as_sequence_gaps(self):
        cell = self.cell
        cell.submit_and_release()
        p = 0.1
        final, _, rig = cell.play("--dropout", str(p), "--seed", "7")
        s = rig.stats()
        n = s["samples"]
        self.assertGreater(n, 700)
        # Every sample the daemon followed or skipped lies between its first and its last one:
        # the rig's drops before the first and after the last are invisible (a run of drops
        # longer than 5 at p = 0.1 has odds 1e-5).
        self.assertLessEqual(final.updates + final.samples_dropped, n)
        self.assertGreaterEqual(final.updates + final.samples_dropped, n - 10)
        self.assertLessEqual(final.updates, n - s["dropped"])
        # What samples_dropped counts: the rig's drops (binomial(n, p)); the CAN decoder takes
        # the frame after a run of drops shorter than its max_counter_step (docs/PROTOCOLS.md,
        # "Counter and CRC"; a run of 15 at p = 0.1 has odds 1e-15), so nothing more; plus the
        # samples a busy daemon skipped (it steps on the newest pose: at most 5 % of n here).
        busy = 0.05 * n
        self.assertGreaterEqual(final.samples_dropped, s["dropped"] - 10)
        self.assertLessEqual(final.samples_dropped, s["dropped"] + busy)
        # The same from the rate alone: 4 sigma of binomial(n, p) either side.
        sigma = math.sqrt(n * p * (1 - p))
        self.assertGreaterEqual(final.samples_dropped, n * p - 4 * sigma - 10)
        self.assertLessEqual(final.samples_dropped, n * p + 4 * sigma + busy)
        # A dropped sample's dwell goes to the next one: the removal stays the job's.
        ratio = final.removed_volume_mm3 / cell.result.removed_volume_mm3
        self.assertAlmostEqual(ratio, 1.0, delta=0.04)
        self.assertNotIn("force", [a.kind for a in final.alerts])
        # ... and where the job removes it: the gaps' dwell is spread along the path.
        live_d, job_d = cell.as_ground_and_job_d()
        depth = max_removal(job_d)
        worst = max_deviation(live_d, job_d)
        self.assertLess(worst, 0.1 * depth, "as-ground d off the job's by %.4f mm" % worst)

    # --------------------------------------------------------------------------------------
    # c. latency

    def test_latency_shifts_the_record_and_changes_nothing_else(self):
        cell = self.cell
        cell.submit_and_release()
        latency_ms = 250  # below the 300 ms heartbeat timeout: the gap after the lead-in
        final, streamed, rig = cell.play("--latency-ms", str(latency_ms))
        s = rig.stats()
        self.assertEqual(s["dropped"], 0)
        self.assertGreater(final.updates, 100)
        self.assertGreaterEqual(final.updates + final.samples_dropped, s["samples"] - 2)
        ratio = final.removed_volume_mm3 / cell.result.removed_volume_mm3
        self.assertAlmostEqual(ratio, 1.0, delta=0.03)
        self.assertEqual([a.kind for a in final.alerts if a.kind in ("link", "force", "pose")],
                         [])
        _, rows = csv_rows(cell.artefact("live.csv"))
        first_ms, last_ms = int(rows[0][1]), int(rows[-1][1])
        # The rig starts its lead-in when it says "playing"; the first sample leaves
        # lead-in + latency later (without the latency: lead-in plus a few ms).
        delay_ms = first_ms - rig.playing_ms()
        sys.stderr.write("\n  latency: first update %.0f ms after the rig started" % delay_ms)
        self.assertGreaterEqual(delay_ms, LEAD_IN_MS + latency_ms - 100)  # the line is read late
        self.assertLess(delay_ms, LEAD_IN_MS + latency_ms + 1000)
        # The record spans the program: 3 s, whatever the latency.
        self.assertAlmostEqual((last_ms - first_ms) / 1000.0, 3.0, delta=0.15)

    # --------------------------------------------------------------------------------------
    # d. injected faults

    def test_silence_shows_as_a_fault_alerts_and_recovers(self):
        cell = self.cell
        cell.submit_and_release()
        fault_at, fault_ms = 250, 500
        final, streamed, rig = cell.play("--fault-at", str(fault_at), "--fault-ms", str(fault_ms),
                                         "--fault-kind", "silence")
        s = rig.stats()
        silenced = s["silenced"]
        self.assertEqual(silenced, fault_ms * RATE_HZ // 1000)
        running = [st for st in streamed if st.running and st.updates > 0]
        fault_at_k = next((k for k, st in enumerate(running)
                           if st.pose_source.startswith("cannelloni: fault")), None)
        self.assertIsNotNone(fault_at_k, "expected pose_source to show the silence as a fault: "
                             "%s" % sorted({st.pose_source for st in running}))
        faulted = running[fault_at_k]
        self.assertGreater(faulted.updates, fault_at - 30)
        self.assertLess(faulted.updates, fault_at + 5)
        recovered = [st for st in running[fault_at_k:]
                     if st.pose_source.startswith("cannelloni: monitoring")]
        self.assertTrue(recovered, "expected pose_source to be back to monitoring after it")
        self.assertGreater(recovered[0].updates, faulted.updates)
        self.assertGreater(final.updates, recovered[0].updates + 200,
                           "expected live mode to follow the rest of the program")
        link = [a for a in final.alerts if a.kind == "link"]
        self.assertEqual(len(link), 1, [a.what for a in final.alerts])
        self.assertIn("no pose", link[0].what)
        self.assertLess(abs(link[0].update - fault_at), 30, link[0].what)
        # The silence is a gap in the sequence: its samples are counted as dropped (and the
        # frame after it, dropped by the decoder for the counter jump).
        self.assertGreaterEqual(final.samples_dropped, silenced)
        self.assertLessEqual(final.samples_dropped, silenced + 1 + 0.05 * s["samples"])
        # The wheel went on along the path during the silence: the prediction spreads the
        # silence's dwell over that stretch (LiveSimulation::Feed's `missed`) instead of grinding
        # it all in at the first sample after it (which would leave a 0.03 mm deep spot there).
        live_d, job_d = cell.as_ground_and_job_d()
        depth = max_removal(job_d)
        worst = max_deviation(live_d, job_d)
        sys.stderr.write("\n  silence: as-ground d at most %.4f mm off the job's (removal %.4f mm)"
                         % (worst, depth))
        self.assertLess(worst, 0.25 * depth, "as-ground d off the job's by %.4f mm" % worst)
        ratio = final.removed_volume_mm3 / cell.result.removed_volume_mm3
        self.assertAlmostEqual(ratio, 1.0, delta=0.04)

    def test_heartbeat_fault_shows_in_the_live_state(self):
        cell = self.cell
        cell.submit_and_release()
        cell.start_live()
        probe = cell.state()
        if "(cell link" not in probe.pose_source:
            cell.stop_live()
            self.skipTest("this daemon does not hand live mode the cell link's state "
                          "(LiveRunner's cell_link; pose_source is %r)" % probe.pose_source)
        cell.stop_live()
        fault_at, fault_ms = 250, 500
        final, streamed, rig = cell.play("--fault-at", str(fault_at), "--fault-ms", str(fault_ms))
        running = [st for st in streamed if st.running and st.updates > 0]
        # The flag's fault, not the stale heartbeat after the rig has finished.
        marker = "(cell link fault: the cell reports a fault in its heartbeat)"
        first = next((k for k, st in enumerate(running) if marker in st.pose_source), None)
        self.assertIsNotNone(first, sorted({st.pose_source for st in running}))
        self.assertGreater(running[first].updates, fault_at - 30)
        self.assertLess(running[first].updates, fault_at + 30)
        last = max(k for k, st in enumerate(running) if marker in st.pose_source)
        self.assertTrue(any("(cell link fault" not in st.pose_source
                            and st.updates > running[last].updates
                            for st in running[last:]),
                        "expected the cell link to recover when the heartbeat does: %s"
                        % [st.pose_source for st in running[last:last + 5]])
        # Samples came all along: the pose source itself stayed monitoring.
        self.assertTrue(running[first].pose_source.startswith("cannelloni: monitoring"))
        link = [a for a in final.alerts if a.kind == "link"]
        self.assertEqual(len(link), 1, [a.what for a in final.alerts])
        self.assertIn("heartbeat", link[0].what)
        # The samples went on: nothing is lost, the removal is the job's.
        self.assertAlmostEqual(final.removed_volume_mm3 / cell.result.removed_volume_mm3, 1.0,
                               delta=0.03)


if __name__ == "__main__":
    argv = h.parse_args()
    parser = argparse.ArgumentParser()
    parser.add_argument("--rig", required=True, help="the surfgrind-rig binary")
    args, rest = parser.parse_known_args(argv[1:])
    RIG = args.rig
    unittest.main(argv=[argv[0]] + rest)
