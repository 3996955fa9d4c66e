#!/usr/bin/python3
"""End to end, the Modbus cell link: surfgrindd with a [cell_link] of kind modbus-tcp polling a
robot controller played by Debian's pymodbus (a TCP server on 127.0.0.1 in a child process), and
everything checked the way an operator's tools see it: gRPC (GetLinkStatus, the standard health
service "surfgrind.cell_link") and Prometheus /metrics.

The controller's registers are written here with struct, independently of surfgrind's codec: the
pose x 100.5, y -20.25, z 3.0 mm, q = (0.6, 0, 0.8, 0) as float32, high word first (ABCD), in
holding registers 0..13, and the normal force 123.45 N as an int32 in 0.01 N, low word first
(CDAB), in input registers 100..101. A wrong word order would give a quaternion far from unit
norm, which the poller counts as an error and never publishes; so "monitoring with no poll
errors" already says the pose decoded. The values themselves are read back from the daemon's
own Modbus handshake server ([modbus_server], registers 20..33 and 40..45 of docs/PROTOCOLS.md),
which republishes the latest pose and force for the PLC.

Then the controller goes away: the link must go to fault (stale) and health NOT_SERVING; it comes
back on the same port: the link reconnects and is monitoring again.

Run: daemon_modbus_link_test.py --daemon build/.../surfgrindd --source REPO"""
import importlib.util
import os
import re
import select
import socket
import struct
import subprocess
import sys
import unittest

import daemon_harness as h

POSE = (100.5, -20.25, 3.0, 0.6, 0.0, 0.8, 0.0)  # x, y, z mm; qw, qx, qy, qz
FZ_N = 123.45
FZ_RAW = 12345  # in 0.01 N

# The controller: pymodbus 3.0's asyncio TCP server with a plain sequential datastore in zero
# mode (register 0 is address 0). It prints "serving" once it listens, and runs until killed.
SERVER = r"""
import asyncio, sys
from pymodbus.datastore import ModbusSequentialDataBlock, ModbusServerContext, ModbusSlaveContext
from pymodbus.server.async_io import ModbusTcpServer

port = int(sys.argv[1])
holding = [int(v) for v in sys.argv[2].split(",")]
inputs = [int(v) for v in sys.argv[3].split(",")]

async def main():
    slave = ModbusSlaveContext(hr=ModbusSequentialDataBlock(0, holding),
                               ir=ModbusSequentialDataBlock(0, inputs), zero_mode=True)
    server = ModbusTcpServer(ModbusServerContext(slaves=slave, single=True),
                             address=("127.0.0.1", port), allow_reuse_address=True)
    task = asyncio.create_task(server.serve_forever())
    await server.serving
    print("serving", flush=True)
    await task

asyncio.run(main())
"""


def registers():
    """The holding and input registers of the controller, encoded here with struct."""
    holding = []
    for v in POSE:
        holding += list(struct.unpack(">HH", struct.pack(">f", v)))  # ABCD: high word first
    holding += [0] * 10
    inputs = [0] * 100
    hi, lo = struct.unpack(">HH", struct.pack(">i", FZ_RAW))
    inputs += [lo, hi]  # CDAB: low word first
    inputs += [0] * 10
    return holding, inputs


def free_tcp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def have_pymodbus():
    return importlib.util.find_spec("pymodbus") is not None


class Controller:
    """The pymodbus server as a child process on 127.0.0.1:port."""

    def __init__(self, port, log_path):
        self.port = port
        self.log_path = log_path
        self.proc = None

    def start(self, timeout_s=30):
        holding, inputs = registers()
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, str(self.port), ",".join(map(str, holding)),
             ",".join(map(str, inputs))],
            stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL)
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if ready else b""  # "serving", or b"" at its exit
        if line.strip() != b"serving":
            self.stop()
            with open(self.log_path, errors="replace") as f:
                raise AssertionError("expected the pymodbus server to listen on port %d:\n%s"
                                     % (self.port, f.read()[-3000:]))
        return self

    def stop(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(timeout=30)
            self.proc.stdout.close()
            self.proc = None
        if getattr(self, "_log", None):
            self._log.close()
            self._log = None


@unittest.skipUnless(have_pymodbus(), "Debian's python3-pymodbus is not installed for "
                     "/usr/bin/python3 (apt-get install python3-pymodbus)")
class DaemonModbusLinkTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = h.new_tempdir("surfgrind_modbus_link_")
        h.load_stubs(cls.tmp.name)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def setUp(self):
        root = os.path.join(self.tmp.name, self.id().rsplit(".", 1)[-1])
        os.makedirs(root)
        self.robot_port = free_tcp_port()
        self.plc_port = free_tcp_port()
        while self.plc_port == self.robot_port:
            self.plc_port = free_tcp_port()
        config = h.write_config(os.path.join(root, "surfgrindd.toml"), tokens=[],
                                extra=self.config_text())
        self.controller = Controller(self.robot_port, os.path.join(root, "pymodbus.log"))
        self.addCleanup(self.controller.stop)
        self.controller.start()
        self.daemon = h.Daemon(os.path.join(root, "store"), config_file=config)
        self.addCleanup(self.daemon.stop_quietly)
        self.daemon.start()
        self.release = self.daemon.stubs()["release"]

    def run(self, result=None):
        """Shows the daemon's log when a test fails."""
        failures = len(result.failures) + len(result.errors) if result else 0
        out = super().run(result)
        if result and len(result.failures) + len(result.errors) > failures and \
                getattr(self, "daemon", None):
            sys.stderr.write("surfgrindd log:\n" + self.daemon.log_tail(60))
        return out

    def config_text(self):
        """[cell_link] modbus-tcp at 50 Hz, stale after 5 periods (100 ms), reconnecting within
        200 ms; the register map of registers(); and the PLC's handshake server."""
        pose_fields = ""
        for i, name in enumerate(["x", "y", "z", "qw", "qx", "qy", "qz"]):
            pose_fields += ('[[cell_link.blocks.fields]]\nname = "%s"\noffset = %d\n'
                            'type = "float32"\n%s\n' % (name, 2 * i,
                                                         'unit = "mm"\n' if i < 3 else ""))
        cell_link = (
            "[cell_link]\n"
            'kind = "modbus-tcp"\n'
            'host = "127.0.0.1"\n'
            "port = %d\n"
            "unit_id = 1\n"
            "rate_hz = 50\n"
            "stale_periods = 5\n"
            "reconnect_min_ms = 20\n"
            "reconnect_max_ms = 200\n\n" % self.robot_port)
        pose_block = "[[cell_link.blocks]]\nstart_address = 0\ncount = 14\n\n" + pose_fields
        force_block = ('[[cell_link.blocks]]\nstart_address = 100\ncount = 2\n'
                       'function = "input"\n\n'
                       '[[cell_link.blocks.fields]]\nname = "fz"\noffset = 0\ntype = "int32"\n'
                       'word_order = "CDAB"\nscale = 0.01\nunit = "N"\n\n')
        plc = "[modbus_server]\nenabled = true\nport = %d\n" % self.plc_port
        return cell_link + pose_block + force_block + plc

    # ---- what an operator's tools see ----------------------------------------------------

    def cell_link(self):
        status = self.release.GetLinkStatus(h.PB.svc.GetLinkStatusRequest(), timeout=10)
        self.assertTrue(status.HasField("cell_link"),
                        "expected GetLinkStatus to report the cell link")
        return status.cell_link

    def health(self):
        return h.health_check(self.daemon.channel, "surfgrind.cell_link")

    def metrics(self):
        status, _, text = self.daemon.metrics_text()
        self.assertEqual(status, 200)
        return text

    def metric(self, text, name, **labels):
        """The value of the sample `name{labels}` (labels in any order), None when absent."""
        for line in text.splitlines():
            m = re.match(r"^%s\{([^}]*)\} (\S+)$" % re.escape(name), line)
            if not m:
                continue
            got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            if got == labels:
                return float(m.group(2))
        return None

    def wait_state(self, state, timeout_s=15):
        return h.wait_for(lambda: (lambda c: c if c.state == state else None)(self.cell_link()),
                          timeout_s, "the cell link to be %s" % state)

    # ---- the tests -----------------------------------------------------------------------

    def test_link_monitors_goes_stale_without_the_controller_and_reconnects(self):
        first = self.wait_state("monitoring")
        self.assertEqual(first.link, "modbus-tcp")
        self.assertEqual(first.detail, "")
        self.assertEqual(set(first.counters),
                         {"polls", "poll_errors", "missed_cycles", "reconnects"})
        second = h.wait_for(
            lambda: (lambda c: c if c.counters["polls"] >= first.counters["polls"] + 10
                     else None)(self.cell_link()), 10, "the poll counter to grow")
        self.assertEqual(second.counters["poll_errors"], 0,
                         "expected every poll of a good map to succeed: %s" % second)
        self.assertEqual(second.counters["reconnects"], 0)
        h.wait_for(lambda: self.health() == h.HEALTH_SERVING, 10,
                   "health surfgrind.cell_link SERVING")

        text = h.wait_for(lambda: (lambda t: t if self.metric(
            t, "surfgrind_cell_link_state", link="modbus-tcp", state="monitoring") == 1 else None)(
                self.metrics()), 10, "surfgrind_cell_link_state monitoring 1 in /metrics")
        for state in ("unconfigured", "armed", "fault"):
            self.assertEqual(self.metric(text, "surfgrind_cell_link_state", link="modbus-tcp",
                                         state=state), 0, state)
        polls = self.metric(text, "surfgrind_cell_link_events_total", link="modbus-tcp",
                            event="polls")
        self.assertIsNotNone(polls, "expected surfgrind_cell_link_events_total polls:\n" + text)
        self.assertGreater(polls, 0)
        for event in ("poll_errors", "missed_cycles", "reconnects"):
            self.assertIsNotNone(self.metric(text, "surfgrind_cell_link_events_total",
                                             link="modbus-tcp", event=event), event)
        self.assertIn("# TYPE surfgrind_cell_link_events_total counter", text)
        self.assertIn("# TYPE surfgrind_cell_link_state gauge", text)
        h.wait_for(lambda: (self.metric(self.metrics(), "surfgrind_cell_link_events_total",
                                        link="modbus-tcp", event="polls") or 0) > polls, 10,
                   "the polls counter in /metrics to grow")

        # The controller goes away: stale, a fault, NOT_SERVING.
        self.controller.stop()
        fault = self.wait_state("fault")
        self.assertTrue(fault.detail.startswith("stale: "), fault.detail)
        h.wait_for(lambda: self.health() == h.HEALTH_NOT_SERVING, 10,
                   "health surfgrind.cell_link NOT_SERVING once the link is stale")
        h.wait_for(lambda: self.cell_link().counters["poll_errors"] > 0, 10,
                   "the failed polls and connects to be counted")
        h.wait_for(lambda: self.metric(self.metrics(), "surfgrind_cell_link_state",
                                       link="modbus-tcp", state="fault") == 1, 10,
                   "surfgrind_cell_link_state fault 1")

        # It comes back on the same port: reconnected, monitoring, SERVING.
        self.controller.start()
        back = self.wait_state("monitoring")
        self.assertGreaterEqual(back.counters["reconnects"], 1)
        self.assertEqual(back.detail, "")
        h.wait_for(lambda: self.health() == h.HEALTH_SERVING, 10,
                   "health surfgrind.cell_link SERVING after the reconnect")
        h.wait_for(lambda: (self.metric(self.metrics(), "surfgrind_cell_link_events_total",
                                        link="modbus-tcp", event="reconnects") or 0) >= 1, 10,
                   "surfgrind_cell_link_events_total reconnects >= 1")

    def test_the_polled_pose_and_force_reach_the_plc_map(self):
        from pymodbus.client import ModbusTcpClient
        self.wait_state("monitoring")
        plc = ModbusTcpClient("127.0.0.1", port=self.plc_port, timeout=5)
        self.assertTrue(plc.connect(), "expected the daemon's Modbus server on port %d"
                        % self.plc_port)
        try:
            def read():
                rr = plc.read_holding_registers(0, 107, slave=1)
                return None if rr.isError() else rr.registers

            def f32(regs, addr):
                return struct.unpack(">f", struct.pack(">HH", regs[addr], regs[addr + 1]))[0]

            # docs/PROTOCOLS.md: 20..33 the live pose (7 x f32, ABCD), 40..45 Fx, Fy, Fz (f32).
            regs = h.wait_for(lambda: (lambda r: r if r and f32(r, 20) != 0 else None)(read()),
                              10, "the daemon to publish the polled pose to the PLC map")
            got = [f32(regs, 20 + 2 * i) for i in range(7)]
            for name, want, value in zip(["x", "y", "z", "qw", "qx", "qy", "qz"], POSE, got):
                # float32 both ways; the quaternion is normalised (0.6f, 0.8f are off by ~1e-8).
                self.assertAlmostEqual(value, want, delta=1e-5, msg=name)
            regs = h.wait_for(lambda: (lambda r: r if r and f32(r, 44) != 0 else None)(read()),
                              10, "the daemon to publish the polled force to the PLC map")
            self.assertAlmostEqual(f32(regs, 44), FZ_N, delta=1e-4, msg="Fz")
        finally:
            plc.close()


if __name__ == "__main__":
    unittest.main(argv=h.parse_args(), verbosity=2)
