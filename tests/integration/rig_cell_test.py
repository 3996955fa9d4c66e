#!/usr/bin/python3
"""A whole cell on virtual buses, with surfgrind-rig as the cell PLC and as the robot controller.

1. The rig as the PLC and the robot: surfgrindd has a [modbus_server] and a cannelloni cell link;
   an operator stores the program for the PLC over gRPC. The rig validates it over the Modbus
   handshake, reads PASS, releases it, and plays it over CAN-over-UDP with the force 10 % above
   plan. The daemon follows the released program live by itself (no StartLive): the live
   prediction removes 1.1 times the job's volume (Hammann, pressure exponent 1) and a force
   alert fires. The release is audited as the PLC's.
2. The rig as a Modbus TCP robot controller: the daemon's cell link is the `modbus-tcp` poller,
   configured with what `surfgrind-rig --print-daemon-config` prints (so the printed config is
   the one tested), polling the rig's registers at 250 Hz while it plays; the same 1.1 ratio and
   force alert, through registers instead of frames.

The job is examples/plate_pass.json shortened to x 20..50 mm (3 s of program), band +-1 mm (PASS).

Run: rig_cell_test.py --daemon build/.../surfgrindd --rig build/.../surfgrind-rig --source REPO"""
import argparse
import os
import socket
import subprocess
import sys
import unittest

import daemon_harness as h

RIG = None


class RigCell(h.ShortJobTestCase):
    tmp_prefix = "surfgrind_rig_cell_"

    def start_daemon(self, name, extra):
        root = os.path.join(self.tmp.name, name)
        os.makedirs(root)
        config = h.write_config(os.path.join(root, "surfgrindd.toml"), tokens=[], extra=extra)
        return h.Daemon(os.path.join(root, "store"), config_file=config).start()

    def job_result(self, d, job_id):
        return d.stubs()["jobs"].GetResult(h.PB.svc.GetResultRequest(job_id=job_id),
                                           timeout=30).result

    def check_live(self, final, result, source):
        ratio = final.removed_volume_mm3 / result.removed_volume_mm3
        sys.stderr.write("\n  %s: live/job removed volume %.4f, %d updates, alerts %s"
                         % (source, ratio, final.updates, [a.kind for a in final.alerts]))
        self.assertFalse(final.running)
        self.assertTrue(final.pose_source.startswith(source), final.pose_source)
        self.assertGreater(final.updates, 100)
        self.assertAlmostEqual(ratio, 1.1, delta=0.05,
                               msg="expected 10 % more force to remove 10 % more (alpha = 1)")
        self.assertIn("force", [a.kind for a in final.alerts],
                      "expected a force alert: 10 % is beyond the 5 % band")

    def test_rig_as_the_plc_releases_and_the_daemon_follows_the_play_by_itself(self):
        daemon_udp = h.free_port()
        rig_udp = h.free_port(avoid=(daemon_udp,))
        # The frame block on 29-bit ids at a base past 11 bits, as a cell with extended ids
        # has it: the daemon's [cell_link] and the rig's flags must agree.
        base_id = 0x18FF0000
        d = self.start_daemon("plc", (
            "[cell_link]\n" 'kind = "cannelloni"\n' 'local_address = "127.0.0.1"\n'
            "local_port = %d\n" 'remote_address = "127.0.0.1"\n' "remote_port = %d\n"
            "extended_ids = true\n" "base_id = 0x%X\n\n"
            "[modbus_server]\n" "enabled = true\n" "port = 0\n"
            % (daemon_udp, rig_udp, base_id)))
        try:
            self.assertIsNotNone(d.plc_port, d.port_line)
            s = d.stubs()
            s["plc"].PutPlcProgram(h.PB.svc.PutPlcProgramRequest(
                number=3, submit=h.submit_request(self.job)), timeout=30)
            rig = subprocess.run(
                [RIG, "--plc-server", "127.0.0.1:%d" % d.plc_port, "--plc-program", "3",
                 "--job", self.job_file, "--local-address", "127.0.0.1",
                 "--local-port", str(rig_udp), "--remote", "127.0.0.1:%d" % daemon_udp,
                 "--extended-ids", "--base-id", str(base_id), "--force-scale", "1.1"],
                capture_output=True, text=True, timeout=300)
            self.assertEqual(rig.returncode, 0, "expected the rig's cycle to finish:\n%s\n%s"
                             % (rig.stdout, rig.stderr))
            self.assertIn("verdict PASS", rig.stdout)
            self.assertIn("released", rig.stdout)
            jobs = s["jobs"].ListJobs(h.PB.svc.ListJobsRequest(), timeout=10).jobs
            self.assertEqual(len(jobs), 1)
            job = jobs[0]
            self.assertEqual((job.plc_program_number, job.submitted_by), (3, "plc"))
            self.assertTrue(job.released)
            audit = s["release"].ListAudit(h.PB.svc.ListAuditRequest(job_id=job.job_id),
                                           timeout=10).entries
            self.assertEqual([(a.outcome, a.who) for a in audit], [("released", "plc")])
            live = h.PB.grpc.LiveServiceStub(d.channel)
            # Followed without StartLive: the PLC's release started it.
            state = live.StopLive(h.PB.svc.StopLiveRequest(), timeout=30)
            self.assertEqual(state.job_id, job.job_id)
            self.check_live(state, self.job_result(d, job.job_id), "cannelloni")
        except Exception:
            sys.stderr.write("surfgrindd log:\n" + d.log_tail(60))
            raise
        finally:
            d.terminate()

    def test_rig_as_a_modbus_robot_controller_drives_live_mode(self):
        port = h.free_port(socket.SOCK_STREAM)
        printed = subprocess.run([RIG, "--print-daemon-config", "--modbus-listen",
                                  "127.0.0.1:%d" % port], capture_output=True, text=True,
                                 timeout=30)
        self.assertEqual(printed.returncode, 0, printed.stderr)
        self.assertIn('kind = "modbus-tcp"', printed.stdout)
        d = self.start_daemon("modbus", printed.stdout)
        try:
            s = d.stubs()
            sub = s["jobs"].SubmitProgram(h.submit_request(self.job), timeout=30)
            snaps = h.watch_to_end(s["jobs"], sub.job_id, timeout_s=120)
            self.assertEqual(snaps[-1].verdict, h.PB.report.PASS)
            s["release"].ReleaseProgram(h.PB.svc.ReleaseProgramRequest(
                job_id=sub.job_id, program_sha256=sub.program_sha256), timeout=30)
            live = h.PB.grpc.LiveServiceStub(d.channel)
            self.assertTrue(live.StartLive(h.PB.svc.StartLiveRequest(job_id=sub.job_id),
                                           timeout=30).running)
            # The lead-in gives the poller, backing off while nobody listened, time to connect.
            rig = subprocess.run(
                [RIG, "--bus", "modbus", "--modbus-listen", "127.0.0.1:%d" % port,
                 "--job", self.job_file, "--force-scale", "1.1", "--lead-in-ms", "3000"],
                capture_output=True, text=True, timeout=300)
            self.assertEqual(rig.returncode, 0, rig.stdout + rig.stderr)
            self.assertIn("Modbus robot controller on port %d" % port, rig.stdout)
            final = live.StopLive(h.PB.svc.StopLiveRequest(), timeout=30)
            self.check_live(final, self.job_result(d, sub.job_id), "modbus-tcp")
            status = s["release"].GetLinkStatus(h.PB.svc.GetLinkStatusRequest(), timeout=10)
            self.assertEqual(status.cell_link.link, "modbus-tcp")
            self.assertGreater(status.cell_link.counters["polls"], 500,
                               "expected the poller to have polled through the 3 s program")
        except Exception:
            sys.stderr.write("surfgrindd log:\n" + d.log_tail(60))
            raise
        finally:
            d.terminate()


if __name__ == "__main__":
    argv = h.parse_args()
    parser = argparse.ArgumentParser()
    parser.add_argument("--rig", required=True, help="the surfgrind-rig binary")
    args, rest = parser.parse_known_args(argv[1:])
    RIG = args.rig
    unittest.main(argv=[argv[0]] + rest, verbosity=2)
