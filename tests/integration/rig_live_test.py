#!/usr/bin/python3
"""End to end, live mode over the network: surfgrindd with a [cell_link] of kind cannelloni on
127.0.0.1, and surfgrind-rig, the simulated robot controller and force sensor, playing a released
program to it as CAN frames in UDP datagrams, at the controller's 250 Hz and in real time.

The job is examples/plate_pass.json (1 mm sampling, the Winkler contact model, the band widened to
+-1 mm so that it passes), shortened to x 20..50 mm: 30 mm at 10 mm/s, 3 s of program. With the
rig's force 10 % above plan, Hammann's model with pressure exponent 1 grinds 10 % more: the live
prediction's removed volume is 1.1 times the job's (+-0.03: the samples' intervals come from when
the datagrams arrived, and the first sample has none), and a force alert fires (its band is 5 %).
The control run at the planned force gives 1.0 and no force alert.

Run: rig_live_test.py --daemon build/.../surfgrindd --rig build/.../surfgrind-rig --source REPO"""
import argparse
import os
import subprocess
import sys
import threading
import time
import unittest

import daemon_harness as h

RIG = None


class RigLiveTest(h.ShortJobTestCase):
    tmp_prefix = "surfgrind_rig_live_"

    def run_pass(self, name, force_scale):
        """A fresh daemon and rig; returns (the job's result, the final live state, the streamed
        states, the rig's output)."""
        daemon_port = h.free_port()
        rig_port = h.free_port(avoid=(daemon_port,))
        root = os.path.join(self.tmp.name, name)
        os.makedirs(root)
        config = h.write_config(os.path.join(root, "surfgrindd.toml"), tokens=[], extra=(
            "[cell_link]\n"
            'kind = "cannelloni"\n'
            'local_address = "127.0.0.1"\n'
            "local_port = %d\n"
            'remote_address = "127.0.0.1"\n'
            "remote_port = %d\n" % (daemon_port, rig_port)))
        d = h.Daemon(os.path.join(root, "store"), config_file=config).start()
        try:
            with open(d.log_path, errors="replace") as f:
                log = f.read()
            self.assertIn("cell link: cannelloni 127.0.0.1:%d" % daemon_port, log,
                          "expected the daemon to log the bound cell link port")
            s = d.stubs()
            live = h.PB.grpc.LiveServiceStub(d.channel)
            sub = s["jobs"].SubmitProgram(h.submit_request(self.job), timeout=30)
            snaps = h.watch_to_end(s["jobs"], sub.job_id, timeout_s=120)
            self.assertEqual(snaps[-1].verdict, h.PB.report.PASS,
                             "expected PASS: 0.2 mm of allowance is inside [-1, 1]")
            result = s["jobs"].GetResult(h.PB.svc.GetResultRequest(job_id=sub.job_id),
                                         timeout=30).result
            s["release"].ReleaseProgram(h.PB.svc.ReleaseProgramRequest(
                job_id=sub.job_id, program_sha256=sub.program_sha256), timeout=30)
            started = live.StartLive(h.PB.svc.StartLiveRequest(job_id=sub.job_id), timeout=30)
            self.assertTrue(started.running)

            streamed = []

            def watch():
                for st in live.WatchCell(h.PB.svc.WatchCellRequest(min_interval_ms=20),
                                         timeout=120):
                    streamed.append(st)

            watcher = threading.Thread(target=watch, daemon=True)
            watcher.start()
            rig = subprocess.run(
                [RIG, "--job", self.job_file, "--local-address", "127.0.0.1",
                 "--local-port", str(rig_port), "--remote", "127.0.0.1:%d" % daemon_port,
                 "--force-scale", str(force_scale)],
                capture_output=True, text=True, timeout=120)
            self.assertEqual(rig.returncode, 0, "expected the rig to finish:\n" + rig.stderr)
            time.sleep(0.2)  # the last datagrams reach the daemon
            final = live.StopLive(h.PB.svc.StopLiveRequest(), timeout=30)
            watcher.join(30)
            self.assertFalse(watcher.is_alive(), "expected WatchCell to end with live mode")
            return result, final, streamed, rig.stdout
        except Exception:
            sys.stderr.write("surfgrindd log:\n" + d.log_tail(60))
            raise
        finally:
            d.terminate()

    def check_common(self, result, final, streamed, rig_out):
        sys.stderr.write("\n  live/job removed volume %.4f, %d updates, %d dropped, alerts %s; %s"
                         % (final.removed_volume_mm3 / result.removed_volume_mm3, final.updates,
                            final.samples_dropped, [a.kind for a in final.alerts],
                            rig_out.strip().splitlines()[-1]))
        self.assertFalse(final.running)
        self.assertRegex(rig_out, r"\b0 dropped", "expected the rig to drop no sample")
        # 3 s at 250 Hz is 751 samples; a busy daemon coalesces some (it steps on the newest
        # pose, with the time since the last one), so only a floor is checked.
        self.assertGreater(final.updates, 100, rig_out)
        self.assertTrue(final.pose_source.startswith("cannelloni"), final.pose_source)
        self.assertTrue(streamed, "expected WatchCell to stream states")
        self.assertTrue(any(st.running and st.updates > 0 for st in streamed),
                        "expected WatchCell to show live mode running with updates")
        self.assertFalse(streamed[-1].running)
        self.assertGreater(result.removed_volume_mm3, 0)

    def test_force_ten_percent_above_plan_grinds_deeper_and_alerts(self):
        result, final, streamed, rig_out = self.run_pass("above", 1.1)
        self.check_common(result, final, streamed, rig_out)
        ratio = final.removed_volume_mm3 / result.removed_volume_mm3
        self.assertAlmostEqual(ratio, 1.1, delta=0.03,
                               msg="expected 10 % more force to remove 10 % more (alpha = 1)")
        kinds = [a.kind for a in final.alerts]
        self.assertIn("force", kinds, "expected a force alert: 10 % is beyond the 5 % band")
        self.assertAlmostEqual(final.measured_force_n / final.planned_force_n, 1.1, delta=0.01)

    def test_force_as_planned_grinds_as_planned_without_alert(self):
        result, final, streamed, rig_out = self.run_pass("control", 1.0)
        self.check_common(result, final, streamed, rig_out)
        ratio = final.removed_volume_mm3 / result.removed_volume_mm3
        self.assertAlmostEqual(ratio, 1.0, delta=0.03)
        self.assertNotIn("force", [a.kind for a in final.alerts])


if __name__ == "__main__":
    argv = h.parse_args()
    parser = argparse.ArgumentParser()
    parser.add_argument("--rig", required=True, help="the surfgrind-rig binary")
    args, rest = parser.parse_known_args(argv[1:])
    RIG = args.rig
    unittest.main(argv=[argv[0]] + rest)
