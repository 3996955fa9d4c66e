#!/usr/bin/python3
"""The cell PLC's whole validate-and-release handshake against the real surfgrindd, with Debian's
python3-pymodbus as the third-party PLC: a daemon with [modbus_server] enabled (port 0, its port
read from its port line) and the directory release link; PLC programs stored over gRPC
(PlcProgramService); then the PLC alone, over Modbus TCP, validates them, reads the verdict and the
results in µm, releases the passing one and is refused the rejected one, survives a dropped
connection, and is refused a release once its heartbeat stops. Every refusal is audited.

The register numbers and encodings are those of docs/PROTOCOLS.md, written out here, and 32-bit
values are decoded with struct (big-endian words, ABCD), not with surfgrind's codec. Expected
values come from the daemon's own GetResult over gRPC, a second, independent channel, and from the
band: undercut = max error - upper limit, in whole µm.

Run: plc_handshake_test.py --daemon build/.../surfgrindd --source REPO [unittest options]"""
import os
import socket
import struct
import threading
import time
import unittest

from pymodbus.client import ModbusTcpClient

import daemon_harness as h

# Holding registers, 0-based (docs/PROTOCOLS.md, "# Modbus").
STATUS, JOB_STATE, ACK_SEQ, ERROR_CODE, PROGRESS, JOB_NUMBER = 1, 2, 3, 4, 5, 6
MAX_ERROR, RMS_ERROR, REMOVED_VOLUME, MAX_UNDERCUT, MAX_GOUGE, VERDICT = 8, 10, 12, 14, 16, 18
PROGRAM_NUMBER = 36
PLC_HEARTBEAT, COMMAND, REQ_SEQ, CMD_PROGRAM, CMD_JOB = 100, 101, 102, 103, 105
COUNT = 107
# Status bits.
READY, RESULT_VALID, RESULT_PASS, RELEASE_ARMED, RELEASED, PLC_STALE = 0, 2, 3, 7, 8, 9
# Commands and their error codes.
VALIDATE, RELEASE, CANCEL = 1, 2, 3
OK, HEARTBEAT_STALE, REFUSED, NOT_FOUND = 0, 2, 3, 4
SUCCEEDED_STATE, PASS, REJECTED = 5, 1, 2
UNIT = 1


def u32(regs, a):
    return struct.unpack(">I", struct.pack(">HH", regs[a], regs[a + 1]))[0]


def i32(regs, a):
    return struct.unpack(">i", struct.pack(">HH", regs[a], regs[a + 1]))[0]


def f32(regs, a):
    return struct.unpack(">f", struct.pack(">HH", regs[a], regs[a + 1]))[0]


def as_f32(x):
    return struct.unpack(">f", struct.pack(">f", x))[0]


def bit(regs, n):
    return (regs[STATUS] >> n) & 1


class Plc:
    """The PLC: a command connection, and a heartbeat on a connection of its own every 20 ms (as
    a PLC task would run it)."""

    def __init__(self, port):
        self.port = port
        self.client = self._connect()
        self.seq = self.read()[ACK_SEQ]
        self._beating = False
        self._beat = None

    def _connect(self):
        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=3)
        if not c.connect():
            raise AssertionError("expected the PLC to connect to 127.0.0.1:%d" % self.port)
        return c

    def start_heartbeat(self):
        self._beating = True

        def beat():
            c = self._connect()
            n = 0
            while self._beating:
                n = (n + 1) & 0xFFFF
                c.write_registers(PLC_HEARTBEAT, [n], slave=UNIT)
                time.sleep(0.02)
            c.close()

        self._beat = threading.Thread(target=beat, daemon=True)
        self._beat.start()

    def stop_heartbeat(self):
        self._beating = False
        if self._beat:
            self._beat.join(timeout=5)

    def reconnect(self):
        self.client.close()
        self.client = self._connect()

    def read(self):
        rsp = self.client.read_holding_registers(0, COUNT, slave=UNIT)
        if rsp.isError():
            raise AssertionError("expected registers 0..106 to be readable: %s" % rsp)
        return rsp.registers

    def write(self, addr, values):
        return self.client.write_registers(addr, values, slave=UNIT)

    def command(self, command, program=0, job=0, timeout_s=30):
        """Parameters first, then the next req_seq (the daemon acts on its change); returns the
        registers once ack_seq shows it."""
        self.seq = (self.seq + 1) & 0xFFFF
        for addr, values in ((COMMAND, [command]),
                             (CMD_PROGRAM, [program >> 16, program & 0xFFFF, job >> 16,
                                            job & 0xFFFF]),
                             (REQ_SEQ, [self.seq])):
            rsp = self.write(addr, values)
            if rsp.isError():
                raise AssertionError("expected the write of %d to succeed: %s" % (addr, rsp))
        return h.wait_for(lambda: (lambda r: r if r[ACK_SEQ] == self.seq else None)(self.read()),
                          timeout_s, "ack_seq %d for command %d" % (self.seq, command),
                          interval_s=0.01)

    def await_result(self, job_number, timeout_s=120):
        return h.wait_for(
            lambda: (lambda r: r if bit(r, RESULT_VALID) and u32(r, JOB_NUMBER) == job_number
                     else None)(self.read()),
            timeout_s, "a result for job number %d" % job_number, interval_s=0.05)


def setUpModule():
    global TMP
    TMP = h.new_tempdir("surfgrind_plc_")
    h.load_stubs(TMP.name)


def tearDownModule():
    TMP.cleanup()


class PlcHandshake(unittest.TestCase):
    """One daemon; the steps run in name order and build on each other."""

    @classmethod
    def setUpClass(cls):
        root = os.path.join(TMP.name, "served")
        os.makedirs(root)
        cls.release_dir = os.path.join(root, "release")
        os.mkdir(cls.release_dir)
        config = h.write_config(
            os.path.join(root, "surfgrindd.toml"), [], release_dir=cls.release_dir,
            extra="\n".join(["[modbus_server]", "enabled = true", 'bind_address = "127.0.0.1"',
                             "port = 0", "heartbeat_period_ms = 20",
                             "plc_heartbeat_period_ms = 50", "plc_stale_periods = 4", ""]))
        cls.daemon = h.Daemon(os.path.join(root, "store"), config_file=config,
                              log_path=os.path.join(root, "surfgrindd.log")).start()
        if cls.daemon.plc_port is None:
            raise AssertionError("expected the port line to name the PLC Modbus port: %r"
                                 % cls.daemon.port_line)
        s = cls.daemon.stubs()
        cls.jobs, cls.release, cls.plc_programs = s["jobs"], s["release"], s["plc"]
        cls.state = {}

    @classmethod
    def tearDownClass(cls):
        if "plc" in cls.state:
            cls.state["plc"].stop_heartbeat()
        cls.daemon.stop_quietly()

    def need(self, *keys):
        for k in keys:
            if k not in self.state:
                self.fail("an earlier step did not produce %r; see its failure" % k)
        return [self.state[k] for k in keys]

    def job_of_number(self, number):
        for j in self.jobs.ListJobs(h.PB.svc.ListJobsRequest(), timeout=10).jobs:
            if j.plc_job_number == number:
                return j
        self.fail("expected a job with PLC number %d in ListJobs" % number)

    def audit(self):
        return list(self.release.ListAudit(h.PB.svc.ListAuditRequest(), timeout=10).entries)

    # -----------------------------------------------------------------------------------------

    def test_01_operator_stores_programs_for_the_plc(self):
        passing = h.plate_job(spacing_mm=1.0, contact_model="WINKLER")
        passing.program.name = "plate-wide-band"
        passing.tolerance.lower_mm, passing.tolerance.upper_mm = -1.0, 1.0
        rejected = h.plate_job(spacing_mm=1.0, contact_model="WINKLER")  # 0.2 mm vs +-0.02 mm
        rejected.program.name = "plate-narrow-band"
        p7 = self.plc_programs.PutPlcProgram(
            h.PB.svc.PutPlcProgramRequest(number=7, submit=h.submit_request(passing)), timeout=30)
        self.assertEqual(p7.number, 7)
        self.assertEqual(p7.program_name, "plate-wide-band")
        self.plc_programs.PutPlcProgram(
            h.PB.svc.PutPlcProgramRequest(number=8, submit=h.submit_request(rejected)), timeout=30)
        listed = self.plc_programs.ListPlcPrograms(h.PB.svc.ListPlcProgramsRequest(), timeout=10)
        self.assertEqual([p.number for p in listed.programs], [7, 8])
        # A malformed program is refused when stored, naming the field under submit.
        bad = h.plate_job()
        bad.program.paths[0].points[0].feed_mm_per_s = float("nan")
        code, details = _code_of(self.plc_programs.PutPlcProgram,
                                 h.PB.svc.PutPlcProgramRequest(number=9,
                                                               submit=h.submit_request(bad)))
        self.assertEqual(code, h.grpc.StatusCode.INVALID_ARGUMENT)
        self.assertIn("submit.program.paths[0].points[0]", details)
        self.state["programs"] = True

    def test_02_plc_connects_and_read_only_registers_refuse_writes(self):
        self.need("programs")
        plc = Plc(self.daemon.plc_port)
        self.state["plc"] = plc
        rsp = plc.write(ERROR_CODE, [1])
        self.assertTrue(rsp.isError(), "expected a write to register 4 (read-only) to fail")
        self.assertEqual(getattr(rsp, "exception_code", None), 2,
                         "expected exception 2, ILLEGAL DATA ADDRESS")
        regs = plc.read()
        self.assertEqual(bit(regs, PLC_STALE), 1, "expected a stale PLC before any heartbeat")
        self.assertEqual(bit(regs, RELEASE_ARMED), 0)
        plc.start_heartbeat()
        h.wait_for(lambda: (lambda r: not bit(r, PLC_STALE) and bit(r, RELEASE_ARMED))(plc.read()),
                   10, "the daemon to see the PLC heartbeat and arm releases")

    def test_03_validate_unknown_program_is_not_found(self):
        (plc,) = self.need("plc")
        regs = plc.command(VALIDATE, program=99)
        self.assertEqual(regs[ERROR_CODE], NOT_FOUND)

    def test_04_validate_passing_program(self):
        (plc,) = self.need("plc")
        regs = plc.command(VALIDATE, program=7)
        self.assertEqual(regs[ERROR_CODE], OK)
        number = u32(regs, JOB_NUMBER)
        self.assertGreater(number, 0)
        self.assertEqual(u32(regs, PROGRAM_NUMBER), 7)
        regs = plc.await_result(number)
        job = self.job_of_number(number)
        self.assertEqual(job.plc_program_number, 7)
        self.assertEqual(job.submitted_by, "plc")
        self.assertEqual(job.state, h.PB.svc.SUCCEEDED)
        result = self.jobs.GetResult(h.PB.svc.GetResultRequest(job_id=job.job_id),
                                     timeout=10).result
        self.assertEqual(result.verdict, h.PB.report.PASS)
        self.assertEqual(regs[JOB_STATE], SUCCEEDED_STATE)
        self.assertEqual(regs[VERDICT], PASS)
        self.assertEqual(bit(regs, RESULT_PASS), 1)
        self.assertEqual(regs[PROGRESS], 1000)
        self.assertGreater(result.removed_volume_mm3, 0)
        self.assertEqual(f32(regs, REMOVED_VOLUME), as_f32(result.removed_volume_mm3))
        self.assertEqual(f32(regs, MAX_ERROR),
                         as_f32(max(abs(result.error.min_mm), abs(result.error.max_mm))))
        self.assertEqual(f32(regs, RMS_ERROR), as_f32(result.error.rms_mm))
        self.assertEqual((i32(regs, MAX_UNDERCUT), i32(regs, MAX_GOUGE)), (0, 0),
                         "expected no undercut or gouge inside [-1, 1] mm")
        self.state["pass"] = (number, job)

    def test_05_validate_rejected_program_shows_undercut_in_micrometres(self):
        (plc,) = self.need("plc")
        regs = plc.command(VALIDATE, program=8)
        self.assertEqual(regs[ERROR_CODE], OK)
        number = u32(regs, JOB_NUMBER)
        regs = plc.await_result(number)
        job = self.job_of_number(number)
        result = self.jobs.GetResult(h.PB.svc.GetResultRequest(job_id=job.job_id),
                                     timeout=10).result
        self.assertEqual(result.verdict, h.PB.report.REJECTED)
        self.assertEqual(regs[VERDICT], REJECTED)
        self.assertEqual(bit(regs, RESULT_PASS), 0)
        undercut_um = (result.error.max_mm - result.upper_mm) * 1000.0
        self.assertGreater(undercut_um, 100, "expected the plate to keep most of its 0.2 mm")
        self.assertEqual(i32(regs, MAX_UNDERCUT), round(undercut_um))
        self.state["reject"] = (number, job)

    def test_06_release_of_the_rejected_job_is_refused_and_audited(self):
        plc, (number, job) = self.need("plc", "reject")
        regs = plc.command(RELEASE, job=number)
        self.assertEqual(regs[ERROR_CODE], REFUSED)
        self.assertEqual(os.listdir(self.release_dir), [],
                         "expected nothing released into the directory")
        last = self.audit()[-1]
        self.assertEqual((last.outcome, last.who, last.job_id), ("refused", "plc", job.job_id))
        self.assertIn("REJECTED", last.reason)

    def test_07_release_of_the_passing_job_reaches_the_controller(self):
        plc, (number, job) = self.need("plc", "pass")
        regs = plc.command(RELEASE, job=number)
        self.assertEqual(regs[ERROR_CODE], OK)
        self.assertEqual(bit(regs, RELEASED), 1)
        released = os.listdir(self.release_dir)
        self.assertTrue(released, "expected the released program in the directory")
        def text(name):
            with open(os.path.join(self.release_dir, name), errors="replace") as f:
                return f.read()

        self.assertTrue(any(job.program_sha256[:12] in text(f) for f in released
                            if os.path.isfile(os.path.join(self.release_dir, f))),
                        "expected a released file to name the program's SHA-256: %r" % released)
        last = self.audit()[-1]
        self.assertEqual((last.outcome, last.who, last.job_id, last.program_sha256),
                         ("released", "plc", job.job_id, job.program_sha256))
        self.assertIn("modbus", last.peer)
        self.assertTrue(self.jobs.GetJob(h.PB.svc.GetJobRequest(job_id=job.job_id),
                                         timeout=10).released)

    def test_08_dropped_connection_reconnects_and_commands_go_on(self):
        (plc,) = self.need("plc")
        # Drop the command connection abruptly, as a pulled cable would (RST, no FIN).
        sock = plc.client.socket
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()
        plc.client.socket = None
        plc.reconnect()
        self.assertEqual(plc.command(RELEASE, job=123456)[ERROR_CODE], NOT_FOUND)
        number, _ = self.need("pass")[0]
        self.assertEqual(plc.command(CANCEL, job=number)[ERROR_CODE], OK,
                         "expected cancelling a finished job to be acknowledged (idempotent)")

    def test_09_release_without_heartbeat_is_refused_and_audited(self):
        plc, (number, job) = self.need("plc", "pass")
        plc.stop_heartbeat()
        h.wait_for(lambda: bit(plc.read(), PLC_STALE), 10, "the PLC heartbeat to go stale")
        regs = plc.command(RELEASE, job=number)
        self.assertEqual(regs[ERROR_CODE], HEARTBEAT_STALE)
        last = self.audit()[-1]
        self.assertEqual((last.outcome, last.who, last.job_id), ("refused", "plc", job.job_id))
        self.assertIn("heartbeat", last.reason)

    def test_10_link_status_and_metrics_show_the_plc_server(self):
        self.need("plc")
        status = self.release.GetLinkStatus(h.PB.svc.GetLinkStatusRequest(), timeout=10)
        self.assertTrue(status.HasField("plc"))
        self.assertEqual(status.plc.state, "monitoring", "expected monitoring: heartbeat stale")
        self.assertEqual(status.plc.counters["port"], self.daemon.plc_port)
        self.assertGreaterEqual(status.plc.counters["commands"], 8)
        self.assertGreaterEqual(status.plc.counters["read_only_rejects"], 1)

        def commands_metric():
            _, _, text = self.daemon.metrics_text()
            for line in text.splitlines():
                if line.startswith('surfgrind_plc_events_total{event="commands"}'):
                    return float(line.split()[-1])
            return None

        h.wait_for(lambda: (commands_metric() or 0) >= 8, 10,
                   "surfgrind_plc_events_total{event=\"commands\"} to count the commands")


def _code_of(rpc, request):
    try:
        rpc(request, timeout=30)
    except h.grpc.RpcError as e:
        return e.code(), e.details()
    raise AssertionError("expected the call to fail, it succeeded")


if __name__ == "__main__":
    unittest.main(argv=h.parse_args(), verbosity=2)
