// `surfgrind-rig`: a simulated robot controller and force sensor for live mode, and a simulated
// cell PLC. It plays a job's program on a cannelloni (CAN over UDP) bus, or serves it as a Modbus
// TCP robot controller that the daemon's `modbus-tcp` cell link polls (rig_modbus.h has the map),
// the way a cell would: the densified contact points
// in real time, sampled at the controller's rate (default 250 Hz), each sample the tool pose
// (the inverse of the daemon's calibration) and the measured normal force (the planned force,
// scaled, with Gaussian noise), and the cell's heartbeat every 100 ms. Dropouts, a transport
// latency and a fault are injected on request: the heartbeat says fault, or the cell goes silent
// (nothing reaches the bus: a pulled cable), from a sample on, for a while or to the end.
// Frames: docs/PROTOCOLS.md "# CAN". As the PLC (--plc-server, rig_plc.h) it first validates a
// stored PLC program over the daemon's Modbus handshake and releases it when it passed, and
// plays the program only once it is released: a whole cell cycle on virtual buses.
//
// Timing (why real time): the daemon takes each sample's dwell from when it arrived, so the
// program runs at its own speed whatever the rate; the rate only sets how often it is sampled.
// A sample at time t carries the contact point whose stretch of the path (its dwell, ending at
// the sum of the dwells so far) holds t, so each point is held for its dwell and the samples'
// intervals add up to the program's duration.
#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <iostream>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "live/live_simulation.h"
#include "rig/rig_modbus.h"
#include "rig/rig_plc.h"
#include "surfgrind/drivers/can/can_link.h"
#include "surfgrind/drivers/can/cannelloni_bus.h"
#include "surfgrind/drivers/can/frames.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/process.h"
#include "surfgrind/sim/error.h"
#include "surfgrind/sim/path/pose.h"

namespace {

using namespace surfgrind;
namespace can = drivers::can;
using Clock = std::chrono::steady_clock;

struct Options {
  std::string job_file;
  std::string bus = "cannelloni";  // or "modbus"
  std::string modbus_listen = "127.0.0.1:0";
  bool print_daemon_config = false;
  std::string plc_server;  // HOST:PORT of the daemon's handshake server; empty: no PLC
  uint32_t plc_program = 0;
  bool plc_no_release = false;
  std::string local_address = "127.0.0.1";
  int local_port = 0;
  std::string remote;  // HOST:PORT
  double rate_hz = 250;
  double force_scale = 1.0;
  double force_noise_n = 0;
  double dropout = 0;
  double latency_ms = 0;
  long long fault_at = -1;               // the first sample of the fault; -1: never
  double fault_ms = 0;                   // how long it lasts; 0: to the end
  std::string fault_kind = "heartbeat";  // or "silence"
  double lead_in_ms = 300;               // heartbeats only, before the first sample
  unsigned seed = 1;
  uint32_t base_id = 0x120;
  bool extended_ids = false;
  bool fd = false;
  std::string mount = "part_on_robot";
  std::string x_tw, x_bc, x_bw, x_tc;  // "x,y,z,qw,qx,qy,qz"; empty: identity
  bool quiet = false;
};

// "x,y,z,qw,qx,qy,qz" (mm, unit quaternion) as an isometry; empty: identity.
Eigen::Isometry3d ParseTransform(const std::string& text, const std::string& flag) {
  Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
  if (text.empty()) return X;
  std::vector<double> v;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t used = 0;
      v.push_back(std::stod(item, &used));
      if (used != item.size()) throw std::invalid_argument(item);
    } catch (const std::exception&) {
      throw Error(ErrorCode::kInvalidArgument, flag, "'" + item + "' is not a number");
    }
  }
  if (v.size() != 7) {
    throw Error(ErrorCode::kInvalidArgument, flag,
                "must be x,y,z,qw,qx,qy,qz (7 numbers), got " + std::to_string(v.size()));
  }
  X.translation() = Eigen::Vector3d(v[0], v[1], v[2]);
  X.linear() = sim::CanonicalQuaternion(v[3], v[4], v[5], v[6], flag).toRotationMatrix();
  return X;
}

live::CellCalibration CalibrationOf(const Options& o) {
  live::CellCalibration cal;
  if (o.mount == "wheel_on_robot") {
    cal.mount = live::Mount::kWheelOnRobot;
  } else if (o.mount != "part_on_robot") {
    throw Error(ErrorCode::kInvalidArgument, "--mount",
                "must be part_on_robot or wheel_on_robot, got '" + o.mount + "'");
  }
  cal.X_TW = ParseTransform(o.x_tw, "--x-tw");
  cal.X_BC = ParseTransform(o.x_bc, "--x-bc");
  cal.X_BW = ParseTransform(o.x_bw, "--x-bw");
  cal.X_TC = ParseTransform(o.x_tc, "--x-tc");
  return cal;
}

// The program's contact points, every path densified with the cell's options and numbered across
// the program, as the daemon's simulation does.
std::vector<sim::ContactPoint> ContactPointsOf(const std::string& job_file) {
  const service::JobFile jf = service::LoadJobFile(job_file);
  const service::CellInputs cell = service::CellFromProto(jf.job.cell(), jf.base_dir);
  const service::ProgramInputs program = service::ProgramFromProto(jf.job.program());
  std::vector<sim::ContactPoint> points;
  for (const auto& path : program.paths) {
    for (const sim::ContactPoint& cp : sim::Densify(path, cell.densify)) points.push_back(cp);
  }
  return points;
}

struct Stats {
  uint64_t samples = 0, sent = 0, dropped = 0, heartbeats = 0, send_errors = 0, silenced = 0;
};

class Rig {
 public:
  // One of `bus` (CAN frames) and `modbus` (the robot controller's registers) is set.
  Rig(const Options& o, std::unique_ptr<can::CanBus> bus, rig::ModbusRobotServer* modbus = nullptr)
      : o_(o), bus_(std::move(bus)), modbus_(modbus), rng_(o.seed) {
    layout_.base_id = o.base_id;
    layout_.extended = o.extended_ids;
    layout_.Validate();
  }

  Stats Play(const std::vector<sim::ContactPoint>& points, const live::CellCalibration& cal) {
    // end_s[i]: when point i's stretch of the path ends.
    std::vector<double> end_s(points.size());
    double t_end = 0;
    for (size_t i = 0; i < points.size(); ++i) end_s[i] = t_end += points[i].dwell_s;
    const double period_s = 1.0 / o_.rate_hz;
    const Clock::time_point start =
        Clock::now() + std::chrono::duration_cast<Clock::duration>(
                           std::chrono::duration<double, std::milli>(o_.lead_in_ms));
    const auto at = [&](double t_s) {
      return start + std::chrono::duration_cast<Clock::duration>(
                         std::chrono::duration<double>(t_s + o_.latency_ms / 1000.0));
    };
    // The lead-in: the cell says it is there before the program starts. A polled controller
    // always has a pose: the robot holds at the first point, the wheel not yet pressed (0 N).
    if (modbus_ && !points.empty()) {
      Eigen::Isometry3d X_WC = Eigen::Isometry3d::Identity();
      X_WC.linear() = points[0].q_WC.toRotationMatrix();
      X_WC.translation() = points[0].p_WC;
      const Eigen::Isometry3d X_BT = live::ToolPoseFor(cal, X_WC);
      modbus_->Publish(X_BT.translation(), Eigen::Quaterniond(X_BT.rotation()), 0.0);
    }
    next_heartbeat_ = Clock::now();
    while (Clock::now() < start) {
      Heartbeat(can::CellStatus::kOk);
      std::this_thread::sleep_until(std::min(start, next_heartbeat_));
    }
    std::bernoulli_distribution drop(o_.dropout);
    std::normal_distribution<double> noise(0.0, o_.force_noise_n);
    size_t cursor = 0;
    const double fault_start_s = static_cast<double>(std::max(0LL, o_.fault_at)) * period_s;
    for (uint64_t k = 0;; ++k) {
      // The last sample comes exactly at the end, so the intervals add up to the program.
      const double t_s = std::min(static_cast<double>(k) * period_s, t_end);
      while (cursor + 1 < points.size() && end_s[cursor] < t_s) ++cursor;
      const sim::ContactPoint& cp = points[cursor];
      const bool fault = o_.fault_at >= 0 && k >= static_cast<uint64_t>(o_.fault_at) &&
                         (o_.fault_ms <= 0 || t_s < fault_start_s + o_.fault_ms / 1000.0);
      const bool silent = fault && o_.fault_kind == "silence";
      std::this_thread::sleep_until(at(t_s));
      if (modbus_) modbus_->SetMute(silent);
      Heartbeat(fault && !silent ? can::CellStatus::kFault : can::CellStatus::kOk, !silent);
      ++stats_.samples;
      // A lost sample still takes its counters, as a frame lost on the bus would.
      const uint8_t pose_counter = pose_counter_++, force_counter = force_counter_++;
      const double measured_n =
          o_.force_scale * cp.force_n + (o_.force_noise_n > 0 ? noise(rng_) : 0.0);
      if (silent) {
        ++stats_.silenced;
      } else if (o_.dropout > 0 && drop(rng_)) {
        ++stats_.dropped;
      } else {
        Eigen::Isometry3d X_WC = Eigen::Isometry3d::Identity();
        X_WC.linear() = cp.q_WC.toRotationMatrix();
        X_WC.translation() = cp.p_WC;
        const Eigen::Isometry3d X_BT = live::ToolPoseFor(cal, X_WC);
        if (modbus_) {
          // The registers of one sample change together; the poll after it reads them.
          modbus_->Publish(X_BT.translation(), Eigen::Quaterniond(X_BT.rotation()), measured_n);
          ++stats_.sent;
          if (t_s >= t_end) break;
          continue;
        }
        can::PoseMessage pose;
        pose.counter = pose_counter;
        pose.frame = drivers::PoseFrame::kTool;
        pose.p_mm = X_BT.translation();
        pose.q = Eigen::Quaterniond(X_BT.rotation());
        can::ForceMessage force;
        force.counter = force_counter;
        force.fz_n = measured_n;
        // The force first: the daemon steps on a new pose and reads the force it has then.
        std::vector<can::CanFrame> frames = {can::EncodeForce(layout_, force)};
        if (o_.fd) {
          frames.push_back(can::EncodePoseFd(layout_, pose));
        } else {
          for (const can::CanFrame& f : can::EncodePoseClassic(layout_, pose)) frames.push_back(f);
        }
        if (SendAll(frames)) ++stats_.sent;
      }
      if (t_s >= t_end) break;
    }
    return stats_;
  }

 private:
  // Sends the heartbeat when it is due (a silent cell's is lost: it takes its counter).
  void Heartbeat(can::CellStatus status, bool send = true) {
    if (modbus_) return;  // a polled controller has no heartbeat frame: staleness is the poll's
    if (Clock::now() < next_heartbeat_) return;
    next_heartbeat_ += std::chrono::milliseconds(100);
    can::HeartbeatMessage hb;
    hb.counter = heartbeat_counter_++;
    hb.status = status;
    if (send && SendAll({can::EncodeHeartbeat(layout_, hb)})) ++stats_.heartbeats;
  }

  // One datagram for the frames (cannelloni batches them until Flush). A lost datagram is
  // counted, as the bus would lose it: the rig goes on.
  bool SendAll(const std::vector<can::CanFrame>& frames) {
    try {
      for (const can::CanFrame& f : frames) bus_->Send(f);
      if (auto* udp = dynamic_cast<can::CannelloniBus*>(bus_.get())) udp->Flush();
      return true;
    } catch (const can::BusError& e) {
      if (e.code() == can::BusErrorCode::kInvalidFrame) throw;  // a value the layout cannot carry
      if (stats_.send_errors++ == 0 && !o_.quiet) {
        std::cerr << "surfgrind-rig: a send failed (counted, going on): " << e.what() << "\n";
      }
      return false;
    }
  }

  const Options& o_;
  std::unique_ptr<can::CanBus> bus_;
  rig::ModbusRobotServer* modbus_;
  can::FrameLayout layout_;
  std::mt19937_64 rng_;
  Stats stats_;
  Clock::time_point next_heartbeat_;
  uint8_t pose_counter_ = 0, force_counter_ = 0, heartbeat_counter_ = 0;
};

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "surfgrind-rig: a simulated robot controller and force sensor; plays a job's program on a "
      "cannelloni (CAN over UDP) bus or as a Modbus TCP robot controller to surfgrindd's cell "
      "link, and as the cell PLC validates and releases it first"};
  Options o;
  app.add_option("--job", o.job_file, "the job file whose program is played")
      ->check(CLI::ExistingFile);
  app.add_option("--bus", o.bus,
                 "cannelloni (CAN over UDP to --remote) or modbus (serve the robot controller's "
                 "registers on --modbus-listen for a modbus-tcp cell link)")
      ->check(CLI::IsMember({"cannelloni", "modbus"}))
      ->capture_default_str();
  app.add_option("--remote", o.remote, "cannelloni: the daemon's cell link, HOST:PORT (IPv4)");
  app.add_option("--modbus-listen", o.modbus_listen,
                 "modbus: where the robot controller listens, HOST:PORT (port 0: any free one, "
                 "printed)")
      ->capture_default_str();
  app.add_flag("--print-daemon-config", o.print_daemon_config,
               "modbus: print the daemon's [cell_link] for this rig's map, and exit");
  app.add_option("--plc-server", o.plc_server,
                 "act as the cell PLC first: the daemon's Modbus handshake server, HOST:PORT");
  app.add_option("--plc-program", o.plc_program,
                 "the stored PLC program to validate (surfgrind plc put N ...)")
      ->check(CLI::Range(1u, 4294967295u));
  app.add_flag("--plc-no-release", o.plc_no_release,
               "validate only: do not release, and do not play");
  app.add_option("--local-address", o.local_address, "where the rig's end listens (IPv4)")
      ->capture_default_str();
  app.add_option("--local-port", o.local_port,
                 "the rig's UDP port; the daemon's cell_link.remote_port (0: any free port)")
      ->check(CLI::Range(0, 65535));
  app.add_option("--rate-hz", o.rate_hz, "samples per second; the program runs in real time")
      ->check(CLI::Range(1.0, 10000.0))
      ->capture_default_str();
  app.add_option("--force-scale", o.force_scale, "the measured force over the planned one")
      ->check(CLI::Range(0.0, 100.0))
      ->capture_default_str();
  app.add_option("--force-noise-n", o.force_noise_n, "Gaussian noise on the force, sigma in N")
      ->check(CLI::Range(0.0, 1000.0));
  app.add_option("--dropout", o.dropout, "the probability that a sample is not sent")
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--latency-ms", o.latency_ms, "every sample leaves this long after its time")
      ->check(CLI::Range(0.0, 10000.0));
  app.add_option("--fault-at", o.fault_at, "the fault starts at this sample");
  app.add_option("--fault-ms", o.fault_ms, "the fault clears after this long (0: it lasts)")
      ->check(CLI::Range(0.0, 3600000.0));
  app.add_option("--fault-kind", o.fault_kind,
                 "heartbeat (it says fault, samples go on) or silence (nothing is sent)")
      ->check(CLI::IsMember({"heartbeat", "silence"}))
      ->capture_default_str();
  app.add_option("--lead-in-ms", o.lead_in_ms, "heartbeats alone before the first sample")
      ->check(CLI::Range(0.0, 60000.0))
      ->capture_default_str();
  app.add_option("--seed", o.seed, "the noise and dropout generator's seed")->capture_default_str();
  app.add_option("--base-id", o.base_id, "the frame block's base id (cell_link.base_id)")
      ->capture_default_str();
  app.add_flag("--extended-ids", o.extended_ids,
               "send the block with 29-bit ids (cell_link.extended_ids)");
  app.add_flag("--fd", o.fd, "send the pose as one CAN FD frame instead of four classic ones");
  app.add_option("--mount", o.mount, "part_on_robot or wheel_on_robot (calibration.mount)")
      ->capture_default_str();
  app.add_option("--x-tw", o.x_tw, "calibration.x_tw as x,y,z,qw,qx,qy,qz (default identity)");
  app.add_option("--x-bc", o.x_bc, "calibration.x_bc");
  app.add_option("--x-bw", o.x_bw, "calibration.x_bw");
  app.add_option("--x-tc", o.x_tc, "calibration.x_tc");
  app.add_flag("-q,--quiet", o.quiet, "print nothing but errors");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int code = app.exit(e);
    return code == 0 ? service::kExitOk : service::kExitUsage;
  }
  try {
    const bool modbus = o.bus == "modbus";
    auto split = [](const std::string& text, const char* flag, int min_port) {
      const size_t c = text.rfind(':');
      int port = -1;
      try {
        size_t used = 0;
        if (c != std::string::npos) port = std::stoi(text.substr(c + 1), &used);
        if (c == std::string::npos || used != text.size() - c - 1) port = -1;
      } catch (const std::exception&) {
        port = -1;
      }
      if (port < min_port || port > 65535) {
        throw Error(ErrorCode::kInvalidArgument, flag,
                    "must be HOST:PORT with a port " + std::to_string(min_port) + "..65535, got '" +
                        text + "'");
      }
      return std::make_pair(text.substr(0, c), port);
    };
    if (o.print_daemon_config) {
      const auto [host, port] = split(o.modbus_listen, "--modbus-listen", 1);
      std::cout << rig::ModbusCellLinkToml(host, port, o.rate_hz);
      return service::kExitOk;
    }
    if (!o.plc_server.empty()) {
      if (o.plc_program == 0) {
        throw Error(ErrorCode::kInvalidArgument, "--plc-program", "is required with --plc-server");
      }
      rig::PlcOptions plc;
      plc.server = o.plc_server;
      plc.program = o.plc_program;
      plc.release = !o.plc_no_release;
      plc.quiet = o.quiet;
      const rig::PlcOutcome r = rig::RunPlcHandshake(plc);
      if (r.error_code != 0) {
        std::cerr << "surfgrind-rig: PLC: " << r.error << "\n";
        return r.error_code == 4 ? service::kExitNotFound : service::kExitFailedPrecondition;
      }
      if (r.verdict != 1) {
        if (!o.quiet) std::printf("surfgrind-rig: PLC: not released: the verdict is not PASS\n");
        return r.job_state == 5 ? service::kExitRejected : service::kExitJobFailed;
      }
      if (o.plc_no_release) return service::kExitOk;
    }
    if (o.job_file.empty()) {
      if (!o.plc_server.empty()) return service::kExitOk;  // the PLC's part alone
      throw Error(ErrorCode::kInvalidArgument, "--job", "is required to play a program");
    }
    if (modbus && o.fault_kind == "heartbeat" && o.fault_at >= 0) {
      throw Error(ErrorCode::kInvalidArgument, "--fault-kind",
                  "heartbeat is a CAN frame; a Modbus robot controller can only go silent "
                  "(--fault-kind silence)");
    }
    const live::CellCalibration cal = CalibrationOf(o);
    const std::vector<sim::ContactPoint> points = ContactPointsOf(o.job_file);
    double duration_s = 0;
    for (const sim::ContactPoint& cp : points) duration_s += cp.dwell_s;
    if (modbus) {
      const auto [host, port] = split(o.modbus_listen, "--modbus-listen", 0);
      rig::ModbusRobotServer server(host, port);
      if (!o.quiet) {
        std::printf("surfgrind-rig: Modbus robot controller on port %d\n", server.port());
        std::printf("surfgrind-rig: playing %zu contact points (%.3f s) at %g Hz on modbus-tcp\n",
                    points.size(), duration_s, o.rate_hz);
        std::fflush(stdout);
      }
      Rig rig(o, nullptr, &server);
      const Stats s = rig.Play(points, cal);
      if (!o.quiet) {
        std::printf(
            "surfgrind-rig: done: %llu samples, %llu sent, %llu dropped, %llu polls, "
            "%llu silenced\n",
            static_cast<unsigned long long>(s.samples), static_cast<unsigned long long>(s.sent),
            static_cast<unsigned long long>(s.dropped),
            static_cast<unsigned long long>(server.requests()),
            static_cast<unsigned long long>(s.silenced));
      }
      return service::kExitOk;
    }
    if (o.remote.empty()) {
      throw Error(ErrorCode::kInvalidArgument, "--remote", "is required with --bus cannelloni");
    }
    const size_t colon = o.remote.rfind(':');
    if (colon == std::string::npos) {
      throw Error(ErrorCode::kInvalidArgument, "--remote", "must be HOST:PORT, got " + o.remote);
    }
    can::CanBusConfig bus;
    bus.kind = "cannelloni";
    bus.local_address = o.local_address;
    bus.local_port = static_cast<uint16_t>(o.local_port);
    bus.remote_address = o.remote.substr(0, colon);
    try {
      const int port = std::stoi(o.remote.substr(colon + 1));
      if (port < 1 || port > 65535) throw std::out_of_range("port");
      bus.remote_port = static_cast<uint16_t>(port);
    } catch (const std::exception&) {
      throw Error(ErrorCode::kInvalidArgument, "--remote",
                  "has no port 1..65535 after the colon: " + o.remote);
    }
    std::unique_ptr<can::CanBus> udp = can::MakeCanBus(bus);
    const std::string name = udp->name();
    if (!o.quiet) {
      std::printf("surfgrind-rig: playing %zu contact points (%.3f s) at %g Hz on %s\n",
                  points.size(), duration_s, o.rate_hz, name.c_str());
      std::fflush(stdout);
    }
    Rig rig(o, std::move(udp));
    const Stats s = rig.Play(points, cal);
    if (!o.quiet) {
      std::printf(
          "surfgrind-rig: done: %llu samples, %llu sent, %llu dropped, %llu heartbeats, "
          "%llu send errors, %llu silenced\n",
          static_cast<unsigned long long>(s.samples), static_cast<unsigned long long>(s.sent),
          static_cast<unsigned long long>(s.dropped), static_cast<unsigned long long>(s.heartbeats),
          static_cast<unsigned long long>(s.send_errors),
          static_cast<unsigned long long>(s.silenced));
    }
    return service::kExitOk;
  } catch (const Error& e) {
    std::cerr << "surfgrind-rig: " << e.what() << "\n";
    return service::ExitCodeFor(e.code());
  } catch (const can::BusError& e) {
    std::cerr << "surfgrind-rig: " << e.what() << "\n";
    return e.code() == can::BusErrorCode::kInvalidConfig ? service::kExitUsage
                                                         : service::kExitUnavailable;
  } catch (const std::exception& e) {
    std::cerr << "surfgrind-rig: " << e.what() << "\n";
    return service::kExitInternal;
  }
}
