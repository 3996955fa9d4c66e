#include "rig/rig_plc.h"

#include <errno.h>
#include <modbus/modbus.h>

#include <atomic>
#include <cstdio>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "surfgrind/drivers/modbus/handshake_server.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::rig {
namespace {

namespace hreg = drivers::modbus::hreg;
using Clock = std::chrono::steady_clock;

constexpr uint16_t kValidate = static_cast<uint16_t>(drivers::modbus::Command::kValidate);
constexpr uint16_t kRelease = static_cast<uint16_t>(drivers::modbus::Command::kRelease);

// One libmodbus TCP connection (a context is not thread-safe: one per thread).
class Connection {
 public:
  Connection(const std::string& host, int port) : ctx_(modbus_new_tcp(host.c_str(), port)) {
    if (!ctx_) {
      throw Error(ErrorCode::kInvalidArgument, "--plc-server",
                  "'" + host + "' is not a numeric IPv4 address");
    }
    modbus_set_response_timeout(ctx_.get(), 2, 0);
    if (modbus_connect(ctx_.get()) != 0) {
      throw Error(
          ErrorCode::kUnavailable, "--plc-server",
          "cannot connect to " + host + ":" + std::to_string(port) + ": " + modbus_strerror(errno));
    }
  }
  ~Connection() {
    if (ctx_) modbus_close(ctx_.get());
  }

  std::vector<uint16_t> ReadAll() {
    std::vector<uint16_t> regs(hreg::kCount);
    if (modbus_read_registers(ctx_.get(), 0, hreg::kCount, regs.data()) != hreg::kCount) {
      throw Error(ErrorCode::kUnavailable, "--plc-server",
                  std::string("reading registers 0..106 failed: ") + modbus_strerror(errno));
    }
    return regs;
  }
  void Write(int addr, const std::vector<uint16_t>& values) {
    if (modbus_write_registers(ctx_.get(), addr, static_cast<int>(values.size()), values.data()) <
        0) {
      throw Error(
          ErrorCode::kUnavailable, "--plc-server",
          "writing register " + std::to_string(addr) + " failed: " + modbus_strerror(errno));
    }
  }

 private:
  struct Free {
    void operator()(modbus_t* m) const { modbus_free(m); }
  };
  std::unique_ptr<modbus_t, Free> ctx_;
};

// 32-bit values in the server's default word order, ABCD (high word first).
uint32_t U32(const std::vector<uint16_t>& r, int a) {
  return (static_cast<uint32_t>(r[a]) << 16) | r[a + 1];
}
float F32(const std::vector<uint16_t>& r, int a) {
  const uint32_t bits = U32(r, a);
  float f;
  static_assert(sizeof f == sizeof bits);
  std::memcpy(&f, &bits, sizeof f);
  return f;
}
std::vector<uint16_t> Words(uint32_t v) {
  return {static_cast<uint16_t>(v >> 16), static_cast<uint16_t>(v & 0xffff)};
}

}  // namespace

PlcOutcome RunPlcHandshake(const PlcOptions& o) {
  const size_t colon = o.server.rfind(':');
  int port = 0;
  try {
    if (colon == std::string::npos) throw std::invalid_argument("no colon");
    size_t used = 0;
    port = std::stoi(o.server.substr(colon + 1), &used);
    if (used != o.server.size() - colon - 1 || port < 1 || port > 65535) {
      throw std::out_of_range("port");
    }
  } catch (const std::exception&) {
    throw Error(ErrorCode::kInvalidArgument, "--plc-server",
                "must be HOST:PORT with a port 1..65535, got '" + o.server + "'");
  }
  const std::string host = o.server.substr(0, colon);
  Connection plc(host, port);

  // The heartbeat task, as a PLC runs it: its own connection, every period.
  std::atomic<bool> beating{true};
  std::atomic<bool> beat_failed{false};
  Connection beat_connection(host, port);
  std::thread beat([&] {
    uint16_t n = 0;
    auto next = Clock::now();
    while (beating) {
      try {
        beat_connection.Write(hreg::kPlcHeartbeat, {++n});
      } catch (const Error&) {
        beat_failed = true;
      }
      next += o.heartbeat_period;
      std::this_thread::sleep_until(next);
    }
  });
  struct Join {
    std::atomic<bool>& beating;
    std::thread& beat;
    ~Join() {
      beating = false;
      beat.join();
    }
  } join{beating, beat};

  auto say = [&](const char* fmt, auto... args) {
    if (o.quiet) return;
    std::printf(fmt, args...);
    std::fflush(stdout);
  };
  auto wait_for = [&](const char* what, std::chrono::milliseconds timeout, auto&& done) {
    const auto until = Clock::now() + timeout;
    for (;;) {
      std::vector<uint16_t> r = plc.ReadAll();
      if (done(r)) return r;
      if (Clock::now() > until) {
        throw Error(ErrorCode::kUnavailable, "--plc-server",
                    std::string("timed out waiting for ") + what);
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
  };

  std::vector<uint16_t> regs = plc.ReadAll();
  uint16_t seq = regs[hreg::kAckSeq];
  // Wait until the daemon sees the heartbeat (before it, a release would be refused).
  wait_for("the daemon to see the PLC heartbeat", std::chrono::seconds(10), [](const auto& r) {
    return (r[hreg::kStatus] & drivers::modbus::kStatusPlcHeartbeatStale) == 0;
  });

  PlcOutcome out;
  auto command = [&](uint16_t cmd, uint32_t program, uint32_t job) {
    ++seq;
    plc.Write(hreg::kCommand, {cmd});
    std::vector<uint16_t> params = Words(program);
    for (uint16_t w : Words(job)) params.push_back(w);
    plc.Write(hreg::kCmdProgramId, params);
    plc.Write(hreg::kReqSeq, {seq});
    regs = wait_for("the daemon to acknowledge the command", std::chrono::seconds(30),
                    [&](const auto& r) { return r[hreg::kAckSeq] == seq; });
    out.error_code = regs[hreg::kErrorCode];
    if (out.error_code != 0) {
      out.error = std::string("command ") + std::to_string(cmd) + " refused with error " +
                  std::to_string(out.error_code) + " (" +
                  drivers::modbus::CommandErrorName(
                      static_cast<drivers::modbus::CommandError>(out.error_code)) +
                  ")";
    }
    return out.error_code == 0;
  };

  say("surfgrind-rig: PLC: validate program %u\n", o.program);
  if (!command(kValidate, o.program, 0)) return out;
  out.job_number = U32(regs, hreg::kJobId);
  say("surfgrind-rig: PLC: job number %u, waiting for its verdict\n", out.job_number);
  regs = wait_for("the verdict", o.result_timeout, [&](const auto& r) {
    return U32(r, hreg::kJobId) == out.job_number &&
           (r[hreg::kStatus] & drivers::modbus::kStatusResultValid) != 0;
  });
  out.job_state = regs[hreg::kJobState];
  out.verdict = regs[hreg::kVerdict];
  out.max_undercut_um = static_cast<int32_t>(U32(regs, hreg::kMaxUndercutUm));
  out.max_gouge_um = static_cast<int32_t>(U32(regs, hreg::kMaxGougeUm));
  out.removed_volume_mm3 = F32(regs, hreg::kRemovedVolumeMm3);
  out.max_abs_error_mm = F32(regs, hreg::kMaxErrorMm);
  say("surfgrind-rig: PLC: verdict %s, max undercut %d um, max gouge %d um, removed %.3f mm^3\n",
      out.verdict == 1   ? "PASS"
      : out.verdict == 2 ? "REJECTED"
                         : "none",
      out.max_undercut_um, out.max_gouge_um, static_cast<double>(out.removed_volume_mm3));
  if (out.verdict != 1 || !o.release) return out;
  if (beat_failed)
    say("surfgrind-rig: PLC: a heartbeat write failed; the release may be refused\n");
  if (!command(kRelease, 0, out.job_number)) return out;
  out.released = (regs[hreg::kStatus] & drivers::modbus::kStatusReleased) != 0;
  say("surfgrind-rig: PLC: job %u released\n", out.job_number);
  return out;
}

}  // namespace surfgrind::rig
