"""Shared pieces of the surfgrindd end-to-end tests: the command line (--daemon, --source), the
Python stubs generated from the repository's protos at test time, the daemon as a child process
(started on port 0, its port read from its stdout, its log kept in a file), bearer-token
metadata, and a minimal protobuf wire codec for the two standard services the test has no Python
modules for (grpc.health.v1 and grpc.reflection.v1alpha).

Everything here talks to the daemon the way a third-party client would: over gRPC on loopback,
with the public .proto files and nothing from the daemon's build besides its binary."""
import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import unittest
import urllib.request

import grpc

ARGS = None
PB = None  # the generated modules, see load_stubs()


def parse_args():
    """Reads --daemon and --source; returns the argv that is left for unittest."""
    global ARGS
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--daemon", required=True, help="the surfgrindd binary")
    parser.add_argument("--source", required=True, help="the repository root")
    ARGS, rest = parser.parse_known_args()
    return [sys.argv[0]] + rest


class _Stubs:
    pass


def load_stubs(tmp_root):
    """Generates the Python code of proto/surfgrind/v1/*.proto into tmp_root with protoc and the
    grpc_python_plugin, and imports it. Returns a namespace with the modules."""
    global PB
    if PB is not None:
        return PB
    out = os.path.join(tmp_root, "stubs")
    os.makedirs(out, exist_ok=True)
    proto_dir = os.path.join(ARGS.source, "proto")
    protos = sorted(os.path.join(proto_dir, "surfgrind", "v1", f)
                    for f in os.listdir(os.path.join(proto_dir, "surfgrind", "v1"))
                    if f.endswith(".proto"))
    res = subprocess.run(
        ["protoc", "-I", proto_dir, "--python_out=" + out, "--grpc_python_out=" + out,
         "--plugin=protoc-gen-grpc_python=/usr/bin/grpc_python_plugin", *protos],
        capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        raise RuntimeError("protoc failed (expected it to generate the stubs):\n" + res.stderr)
    sys.path.insert(0, out)
    from surfgrind.v1 import job_pb2, report_pb2, service_pb2, service_pb2_grpc  # noqa: E402
    PB = _Stubs()
    PB.job = job_pb2
    PB.report = report_pb2
    PB.svc = service_pb2
    PB.grpc = service_pb2_grpc
    return PB


def plate_job(spacing_mm=1.0, contact_model="WINKLER"):
    """examples/plate_pass.json as a surfgrind.v1.Job, parsed with protobuf's own JSON parser,
    with the sampling and contact model given."""
    from google.protobuf import json_format
    with open(os.path.join(ARGS.source, "examples", "plate_pass.json")) as f:
        job = json_format.Parse(f.read(), PB.job.Job())
    job.workpiece.sampling.spacing_mm = spacing_mm
    job.cell.wheel.contact_model = PB.job.ContactModel.Value(contact_model)
    return job


def short_pass_job(tmp_root):
    """The live-mode tests' job: plate_job() at 1 mm sampling with WINKLER, the band widened to
    +-1 mm (so that it passes), shortened to x 20..50 mm (3 s of program at 10 mm/s). Returns
    (the Job, the path of its proto JSON file in tmp_root, for surfgrind-rig)."""
    from google.protobuf import json_format
    job = plate_job(spacing_mm=1.0, contact_model="WINKLER")
    job.tolerance.lower_mm, job.tolerance.upper_mm = -1.0, 1.0
    job.program.paths[0].points[1].position_mm.x = 50
    job.program.name = "plate-short"
    path = os.path.join(tmp_root, "plate_short.json")
    with open(path, "w") as f:
        f.write(json_format.MessageToJson(job))
    return job, path


class ShortJobTestCase(unittest.TestCase):
    """The live-mode tests' fixture: a temporary folder (named after `tmp_prefix`) with the gRPC
    stubs generated into it, and short_pass_job() as cls.job and cls.job_file."""
    tmp_prefix = "surfgrind_live_"

    @classmethod
    def setUpClass(cls):
        cls.tmp = new_tempdir(cls.tmp_prefix)
        load_stubs(cls.tmp.name)
        cls.job, cls.job_file = short_pass_job(cls.tmp.name)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()


def submit_request(job, cell_name=None, idempotency_key=""):
    """A SubmitProgramRequest of a Job: the inline workpiece, the inline cell (or a stored one
    by name), the program and the tolerance."""
    req = PB.svc.SubmitProgramRequest(program=job.program, tolerance=job.tolerance,
                                      idempotency_key=idempotency_key)
    req.workpiece.CopyFrom(job.workpiece)
    if cell_name is None:
        req.cell.CopyFrom(job.cell)
    else:
        req.cell_name = cell_name
    return req


def free_port(kind=socket.SOCK_DGRAM, avoid=()):
    """A UDP (or, with socket.SOCK_STREAM, TCP) port on 127.0.0.1 that was free a moment ago
    (bound to port 0, then closed), not one of `avoid`."""
    while True:
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in avoid:
            return port


def bearer(token):
    return (("authorization", "Bearer " + token),) if token else ()


# ---------------------------------------------------------------------------------------------
# The daemon as a child process.

_PORT_LINE = re.compile(r"surfgrindd: listening on port (\d+)(?:, metrics on port (\d+))?")
_PLC_PORT = re.compile(r"PLC Modbus on port (\d+)")


class Daemon:
    """surfgrindd on 127.0.0.1 port 0, with the store, config and flags given. stderr (the log)
    goes to a file whose tail failure messages show."""

    def __init__(self, store_dir, config_file=None, workers=None, extra=(), log_path=None):
        self.store_dir = store_dir
        self.config_file = config_file
        self.workers = workers
        self.extra = list(extra)
        self.log_path = log_path or os.path.join(os.path.dirname(store_dir.rstrip("/")),
                                                 "surfgrindd.%d.log" % id(self))
        self.proc = None
        self.port = None
        self.metrics_port = None
        self.plc_port = None  # the PLC handshake server's, when [modbus_server] is enabled
        self.port_line = None
        self.channel = None

    def start(self, timeout_s=60):
        cmd = [ARGS.daemon, "--listen", "127.0.0.1:0", "--store", self.store_dir,
               "--metrics-listen", "127.0.0.1:0"]
        if self.config_file:
            cmd += ["--config", self.config_file]
        if self.workers is not None:
            cmd += ["--workers", str(self.workers)]
        cmd += self.extra
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log,
                                     stdin=subprocess.DEVNULL)
        line_box = []

        def read_port_line():
            for raw in self.proc.stdout:
                line = raw.decode(errors="replace")
                if _PORT_LINE.search(line):
                    line_box.append(line)
                    break
            # Keep draining stdout so the daemon never blocks on a full pipe.
            for _ in self.proc.stdout:
                pass

        self._reader = threading.Thread(target=read_port_line, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not line_box:
            if self.proc.poll() is not None:
                raise AssertionError(
                    "expected surfgrindd to print its port line; it exited with %d:\n%s"
                    % (self.proc.returncode, self.log_tail()))
            if time.monotonic() > deadline:
                self.proc.kill()
                raise AssertionError("expected surfgrindd's port line within %d s:\n%s"
                                     % (timeout_s, self.log_tail()))
            time.sleep(0.02)
        m = _PORT_LINE.search(line_box[0])
        self.port = int(m.group(1))
        self.metrics_port = int(m.group(2)) if m.group(2) else None
        self.port_line = line_box[0]
        plc = _PLC_PORT.search(line_box[0])
        self.plc_port = int(plc.group(1)) if plc else None
        self.channel = grpc.insecure_channel("127.0.0.1:%d" % self.port)
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)
        return self

    def stubs(self):
        ch = self.channel
        return {
            "workpieces": PB.grpc.WorkpieceServiceStub(ch),
            "cells": PB.grpc.CellServiceStub(ch),
            "jobs": PB.grpc.JobServiceStub(ch),
            "errors": PB.grpc.ErrorQueryServiceStub(ch),
            "release": PB.grpc.ReleaseServiceStub(ch),
            "plc": PB.grpc.PlcProgramServiceStub(ch),
        }

    def metrics_text(self):
        with urllib.request.urlopen("http://127.0.0.1:%d/metrics" % self.metrics_port,
                                    timeout=10) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read().decode()

    def terminate(self, timeout_s=15):
        """SIGTERM; returns (exit code, seconds it took)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError("expected surfgrindd to exit within %d s of SIGTERM:\n%s"
                                 % (timeout_s, self.log_tail()))
        finally:
            self._close()
        return rc, time.monotonic() - t0

    def kill9(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        self._close()

    def stop_quietly(self):
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)
        self._close()

    def _close(self):
        if self.proc is not None and self.proc.poll() is not None and self.proc.stdout:
            self._reader.join(5)
            self.proc.stdout.close()
        if self.channel is not None:
            self.channel.close()
            self.channel = None
        if getattr(self, "_log", None):
            self._log.close()
            self._log = None

    def log_tail(self, n=40):
        try:
            with open(self.log_path, errors="replace") as f:
                return "".join(f.readlines()[-n:])
        except OSError:
            return "(no log)"


def write_config(path, tokens, release_dir=None, extra=""):
    """A TOML config with [[auth.tokens]] (name, role, token) and the directory release link."""
    lines = []
    for name, role, token in tokens:
        lines += ["[[auth.tokens]]", 'name = "%s"' % name, 'role = "%s"' % role,
                  'token = "%s"' % token, ""]
    if release_dir:
        lines += ["[release]", 'link = "directory"', 'directory = "%s"' % release_dir, ""]
    with open(path, "w") as f:
        f.write("\n".join(lines) + extra)
    return path


def wait_for(predicate, timeout_s, what, interval_s=0.05):
    """Polls predicate() until it returns something truthy; fails saying what was expected."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval_s)
    raise AssertionError("expected %s within %.0f s (last seen: %r)" % (what, timeout_s, last))


def watch_to_end(jobs_stub, job_id, metadata=(), timeout_s=120, min_interval_ms=0):
    """WatchJob until the stream ends; returns the snapshots. Raises grpc.RpcError as it comes."""
    req = PB.svc.WatchJobRequest(job_id=job_id, min_interval_ms=min_interval_ms)
    return list(jobs_stub.WatchJob(req, metadata=metadata, timeout=timeout_s))


def temp_files_under(root):
    """Names that look like an interrupted atomic write: the store's `.<name>.tmp.<hex>`, the
    simulator's `<name>.tmp.<pid>`, the link's `.<file>.tmp.<pid>.<n>`."""
    found = []
    for dirpath, _, files in os.walk(root):
        for f in files:
            if ".tmp." in f or f.endswith(".tmp") or f.endswith("~"):
                found.append(os.path.relpath(os.path.join(dirpath, f), root))
    return found


# ---------------------------------------------------------------------------------------------
# A minimal protobuf wire codec for grpc.health.v1 and grpc.reflection.v1alpha.

def _varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def encode_string_field(field, value):
    """Field `field` (wire type 2, length-delimited) holding the UTF-8 string or bytes."""
    data = value.encode() if isinstance(value, str) else value
    return _varint((field << 3) | 2) + _varint(len(data)) + data


def _read_varint(buf, pos):
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def decode_message(buf):
    """{field number: [values]}: ints for varints, bytes for length-delimited fields."""
    fields = {}
    pos = 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _read_varint(buf, pos)
        elif wire == 2:
            n, pos = _read_varint(buf, pos)
            value = bytes(buf[pos:pos + n])
            pos += n
        elif wire == 1:
            value = bytes(buf[pos:pos + 8])
            pos += 8
        elif wire == 5:
            value = bytes(buf[pos:pos + 4])
            pos += 4
        else:
            raise ValueError("unsupported wire type %d" % wire)
        fields.setdefault(field, []).append(value)
    return fields


_IDENTITY = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)

HEALTH_SERVING = 1
HEALTH_NOT_SERVING = 2


def health_check(channel, service, metadata=(), timeout_s=10):
    """grpc.health.v1.Health/Check; returns the status enum (0 when absent)."""
    call = channel.unary_unary("/grpc.health.v1.Health/Check", **_IDENTITY)
    resp = call(encode_string_field(1, service) if service else b"", metadata=metadata,
                timeout=timeout_s)
    return decode_message(resp).get(1, [0])[0]


def reflection(channel, requests, metadata=(), timeout_s=10):
    """grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo with the encoded
    ServerReflectionRequests given; returns the decoded responses."""
    call = channel.stream_stream(
        "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo", **_IDENTITY)
    return [decode_message(r) for r in call(iter(requests), metadata=metadata,
                                            timeout=timeout_s)]


def reflection_list_services(channel, metadata=()):
    (resp,) = reflection(channel, [encode_string_field(7, "")], metadata)
    if 6 not in resp:
        raise AssertionError("expected a list_services_response (field 6), got fields %s"
                             % sorted(resp))
    services = decode_message(resp[6][0]).get(1, [])
    return [decode_message(s)[1][0].decode() for s in services]


def reflection_file_containing_symbol(channel, symbol, metadata=()):
    """The FileDescriptorProtos (parsed) that the server returns for a symbol."""
    from google.protobuf import descriptor_pb2
    (resp,) = reflection(channel, [encode_string_field(4, symbol)], metadata)
    if 4 not in resp:
        raise AssertionError("expected a file_descriptor_response (field 4) for %s, got fields "
                             "%s" % (symbol, sorted(resp)))
    out = []
    for blob in decode_message(resp[4][0]).get(1, []):
        fd = descriptor_pb2.FileDescriptorProto()
        fd.ParseFromString(blob)
        out.append(fd)
    return out


def new_tempdir(prefix):
    return tempfile.TemporaryDirectory(prefix=prefix)
