// The cell link's timing (issue 5), on 127.0.0.1 and in process only:
//  - BM_Wakeup250Hz: how late a thread wakes for 4 ms deadlines on this machine (cyclictest's
//    measure), for as long as the Modbus poll: the floor under every figure below;
//  - BM_FrameToState: a pose and force frame set sent at 250 Hz on a CAN bus, and the time until
//    the decoded sample is visible through CanLink's PoseSource / ForceSource, with a reader
//    thread calling CanLink::Poll(10 ms) as the daemon's CellLinkRunner does. Buses: the
//    in-process loopback; cannelloni (CAN over UDP) with the sender flushing each frame set as
//    surfgrind-rig does; and cannelloni left to its 1 ms flush timeout (a gateway that batches).
//  - BM_ModbusPoll250Hz: ModbusPoller at 250 Hz against a libmodbus TCP server (the tests' own,
//    tests/drivers/modbus/modbus_test_support.h) serving a robot map (pose 7 x float32 in holding
//    registers, force 3 x float32 in input registers: two requests per cycle), for 60 s.
//  - BM_LiveUpdate: LiveSimulation following the faucet's passing program (examples/
//    faucet_pass.json) sampled at 250 Hz as the rig samples it, the cost of each live update.
//
//   ./build/release/bench/cell_link_bench --benchmark_counters_tabular=true
//
// Environment: SURFGRIND_BENCH_LINK_S (seconds of 250 Hz frames per bus, default 5),
// SURFGRIND_BENCH_POLL_S (seconds of polling, default 60), SURFGRIND_BENCH_LIVE_S (program
// seconds to follow, default 0: the whole program), SURFGRIND_BENCH_LIVE_PACED=1 (feed the live
// simulation in real time, one sample every 4 ms, instead of back to back),
// SURFGRIND_BENCH_LIVE_CSV=DIR (each live update's cost in DIR/live_<contact model>.csv),
// SURFGRIND_BENCH_POLL_CSV=DIR (each poll snapshot's stamp in DIR/poll.csv),
// SURFGRIND_BENCH_RT=1 (the link benchmarks' threads in SCHED_FIFO, where permitted; see below).
// Latencies and costs are in microseconds; p50/p99 are nearest-rank percentiles.
#include <arpa/inet.h>
#include <benchmark/benchmark.h>
#include <netinet/in.h>
#include <pthread.h>
#include <sched.h>
#include <spdlog/spdlog.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "drivers/modbus/modbus_test_support.h"
#include "live/live_simulation.h"
#include "surfgrind/drivers/can/can_link.h"
#include "surfgrind/drivers/can/cannelloni_bus.h"
#include "surfgrind/drivers/can/frames.h"
#include "surfgrind/drivers/can/loopback_bus.h"
#include "surfgrind/drivers/modbus/codec.h"
#include "surfgrind/drivers/modbus/poller.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/simulate.h"

namespace surfgrind {
namespace {

namespace can = drivers::can;
namespace modbus = drivers::modbus;
using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;
using std::chrono::nanoseconds;

constexpr auto kPeriod = std::chrono::microseconds(4000);  // 250 Hz
constexpr double kPeriodUs = 4000.0;

double EnvDouble(const char* name, double fallback) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return fallback;
  char* end = nullptr;
  const double d = std::strtod(v, &end);
  return (end != v && std::isfinite(d) && d >= 0) ? d : fallback;
}

double Us(Clock::duration d) { return std::chrono::duration<double, std::micro>(d).count(); }

// This thread's CPU time, us: what an update cost itself, without the time it waited for a CPU.
double ThreadCpuUs() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) * 1e6 + static_cast<double>(ts.tv_nsec) / 1e3;
}

// Nearest rank: the smallest value with at least p of the values at or below it.
double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  const auto rank = static_cast<std::size_t>(std::ceil(p * static_cast<double>(v.size())));
  return v[std::clamp<std::size_t>(rank, 1, v.size()) - 1];
}

double Max(const std::vector<double>& v) {
  return v.empty() ? NAN : *std::max_element(v.begin(), v.end());
}

double Mean(const std::vector<double>& v) {
  if (v.empty()) return NAN;
  double s = 0;
  for (double x : v) s += x;
  return s / static_cast<double>(v.size());
}

// SURFGRIND_BENCH_RT=1: this thread, and the threads it starts while the guard lives (the
// sender, the reader, the poller, the server), run SCHED_FIFO at priority 10, to tell the code's
// latency from the machine's scheduling under load. The daemon does not do this (a deployment
// could, e.g. systemd's CPUSchedulingPolicy=fifo). Without the privilege it changes nothing and
// the `rt` counter says 0.
class RealTimeGuard {
 public:
  RealTimeGuard() {
    if (EnvDouble("SURFGRIND_BENCH_RT", 0.0) <= 0) return;
    pthread_getschedparam(pthread_self(), &old_policy_, &old_param_);
    sched_param p{};
    p.sched_priority = 10;
    active_ = pthread_setschedparam(pthread_self(), SCHED_FIFO, &p) == 0;
  }
  ~RealTimeGuard() {
    if (active_) pthread_setschedparam(pthread_self(), old_policy_, &old_param_);
  }
  RealTimeGuard(const RealTimeGuard&) = delete;
  RealTimeGuard& operator=(const RealTimeGuard&) = delete;
  bool active() const { return active_; }

 private:
  bool active_ = false;
  int old_policy_ = SCHED_OTHER;
  sched_param old_param_{};
};

// ---------------------------------------------------------------------------------------------
// The machine's own floor: how late a thread wakes for 4 ms deadlines (as cyclictest measures),
// which bounds what any 250 Hz loop here can do.

void BM_Wakeup250Hz(benchmark::State& state) {
  const RealTimeGuard rt;
  state.counters["rt"] = rt.active() ? 1 : 0;
  // As long as the Modbus poll, whose missed cycles it is the floor of.
  const double seconds = EnvDouble("SURFGRIND_BENCH_POLL_S", 60.0);
  const long n = std::max<long>(10, std::lround(seconds * 250.0));
  for (auto _ : state) {
    std::vector<double> late_us;
    late_us.reserve(static_cast<std::size_t>(n));
    const Clock::time_point start = Clock::now() + milliseconds(10);
    for (long k = 1; k <= n; ++k) {
      const Clock::time_point due = start + k * kPeriod;
      std::this_thread::sleep_until(due);
      late_us.push_back(Us(Clock::now() - due));
    }
    std::size_t over = 0, missed = 0;
    for (double us : late_us) {
      over += us > 1000 ? 1 : 0;
      missed += us > kPeriodUs ? 1 : 0;  // so late that a 250 Hz loop would lose a cycle
    }
    state.counters["wakeups"] = static_cast<double>(n);
    state.counters["late_p50_us"] = Percentile(late_us, 0.50);
    state.counters["late_p99_us"] = Percentile(late_us, 0.99);
    state.counters["late_max_us"] = Max(late_us);
    state.counters["late_over_1ms"] = static_cast<double>(over);
    state.counters["late_over_4ms"] = static_cast<double>(missed);
  }
}
BENCHMARK(BM_Wakeup250Hz)->Iterations(1)->UseRealTime()->Unit(benchmark::kMillisecond);

// ---------------------------------------------------------------------------------------------
// Frame to state.

enum class BusKind { kLoopback, kCannelloniFlush, kCannelloniBatched };

// A UDP port on 127.0.0.1 that was free a moment ago (the second of two cannelloni ends must be
// named by the first); 0 when none could be had.
std::uint16_t FreeUdpPort() {
  const int fd = socket(AF_INET, SOCK_DGRAM, 0);
  if (fd < 0) return 0;
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::uint16_t port = 0;
  socklen_t len = sizeof a;
  if (bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0 &&
      getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len) == 0) {
    port = ntohs(a.sin_port);
  }
  close(fd);
  return port;
}

can::CanBusConfig UdpEnd(std::uint16_t local_port, std::uint16_t remote_port) {
  can::CanBusConfig c;
  c.kind = "cannelloni";
  c.local_address = "127.0.0.1";
  c.local_port = local_port;
  c.remote_address = "127.0.0.1";
  c.remote_port = remote_port;
  return c;  // the default 1 ms flush timeout on both ends, as the daemon and the rig have
}

// The link's bus and the sender's (the cell's) end of the same bus.
struct BusPair {
  std::unique_ptr<can::CanBus> link_end;
  std::unique_ptr<can::CanBus> cell_end;
};

BusPair MakeBusPair(BusKind kind) {
  BusPair p;
  if (kind == BusKind::kLoopback) {
    const std::string name = "cell-link-bench-" + std::to_string(::getpid());
    p.link_end = std::make_unique<can::LoopbackBus>(name);
    p.cell_end = std::make_unique<can::LoopbackBus>(name);
    return p;
  }
  // The cell's port is chosen first so that the link's end can name it; another process may
  // take it in between, so try a few.
  for (int attempt = 0;; ++attempt) {
    const std::uint16_t cell_port = FreeUdpPort();
    try {
      auto link_end = std::make_unique<can::CannelloniBus>(UdpEnd(0, cell_port));
      p.cell_end = std::make_unique<can::CannelloniBus>(UdpEnd(cell_port, link_end->local_port()));
      p.link_end = std::move(link_end);
      return p;
    } catch (const can::BusError&) {
      if (attempt == 4) throw;
    }
  }
}

// Sample k (1-based) carries k in the pose's x (mm, exact in the 1 um LSB) and in the force's
// fz (in 0.01 N steps, exact in the int16 LSB), so the reader knows which send it sees.
constexpr long kMaxSamples = 30000;

can::PoseMessage PoseOf(long k) {
  can::PoseMessage pose;
  pose.counter = static_cast<std::uint8_t>(k);
  pose.frame = drivers::PoseFrame::kTool;
  pose.p_mm = Eigen::Vector3d(static_cast<double>(k), 250.0, 400.0);
  pose.q = Eigen::Quaterniond(0.9831727, 0.0324421, -0.1784582, 0.0217171).normalized();
  return pose;
}

can::ForceMessage ForceOf(long k) {
  can::ForceMessage force;
  force.counter = static_cast<std::uint8_t>(k);
  force.fz_n = 0.01 * static_cast<double>(k);
  return force;
}

void BM_FrameToState(benchmark::State& state, BusKind kind) {
  const RealTimeGuard rt;
  state.counters["rt"] = rt.active() ? 1 : 0;
  spdlog::set_level(spdlog::level::warn);
  const double seconds = EnvDouble("SURFGRIND_BENCH_LINK_S", 5.0);
  const long n = std::clamp<long>(std::lround(seconds * 250.0), 10, kMaxSamples - 1);
  for (auto _ : state) {
    BusPair buses;
    try {
      buses = MakeBusPair(kind);
    } catch (const can::BusError& e) {
      state.SkipWithError(e.what());
      return;
    }
    can::CanBus* cell = buses.cell_end.get();
    auto* cell_udp = dynamic_cast<can::CannelloniBus*>(cell);
    const bool flush = kind == BusKind::kCannelloniFlush;
    can::CanLinkConfig config;
    can::CanLink link(std::move(buses.link_end), config);
    link.Start();
    const can::FrameLayout layout = config.layout;

    // When sample k's frame set started to go out (steady clock, ns; 0: not yet).
    std::vector<std::atomic<std::int64_t>> sent(static_cast<std::size_t>(n + 1));
    for (auto& s : sent) s.store(0);
    // When the reader first saw sample k as the newest (ns; 0: never), and the pose's stamp.
    std::vector<std::int64_t> pose_seen(static_cast<std::size_t>(n + 1), 0);
    std::vector<std::int64_t> force_seen(static_cast<std::size_t>(n + 1), 0);
    std::vector<double> stamp_us(static_cast<std::size_t>(n + 1), NAN);
    std::atomic<bool> stop{false};

    // The daemon's reader: Poll with a 10 ms timeout, over and over. After each Poll it looks at
    // the state through the PoseSource / ForceSource interfaces; the sample became visible
    // during that Poll, so the time taken here is an upper bound of the frame-to-state latency.
    std::thread reader([&] {
      const drivers::PoseSource& poses = link;
      const drivers::ForceSource& forces = link;
      long last_pose = -1, last_force = -1;
      while (!stop.load(std::memory_order_relaxed)) {
        link.Poll(milliseconds(10));
        const std::int64_t now = Clock::now().time_since_epoch().count();
        if (const auto pose = poses.LatestPose()) {
          const long k = std::lround(pose->p_mm.x());
          if (k != last_pose && k >= 1 && k <= n) {
            last_pose = k;
            pose_seen[static_cast<std::size_t>(k)] = now;
            const Clock::time_point sent_at{nanoseconds(sent[static_cast<std::size_t>(k)].load())};
            stamp_us[static_cast<std::size_t>(k)] = Us(pose->received - sent_at);
          }
        }
        if (const auto force = forces.LatestForce()) {
          const long k = std::lround(force->normal_n / 0.01);
          if (k != last_force && k >= 1 && k <= n) {
            last_force = k;
            force_seen[static_cast<std::size_t>(k)] = now;
          }
        }
      }
    });

    // The cell: a heartbeat every 100 ms, and every 4 ms the force then the four classic pose
    // parts, each set flushed into one datagram (surfgrind-rig's SendAll) unless batched.
    std::uint64_t send_errors = 0;
    std::uint8_t heartbeat_counter = 0;
    auto send_all = [&](const std::vector<can::CanFrame>& frames) {
      try {
        for (const can::CanFrame& f : frames) cell->Send(f);
        if (flush && cell_udp != nullptr) cell_udp->Flush();
      } catch (const can::BusError&) {
        ++send_errors;
      }
    };
    std::vector<double> send_late_us;
    const Clock::time_point start = Clock::now() + milliseconds(20);
    for (long k = 1; k <= n; ++k) {
      std::this_thread::sleep_until(start + k * kPeriod);
      if (k % 25 == 1) {
        can::HeartbeatMessage hb;
        hb.counter = heartbeat_counter++;
        send_all({can::EncodeHeartbeat(layout, hb)});
      }
      std::vector<can::CanFrame> frames = {can::EncodeForce(layout, ForceOf(k))};
      for (const can::CanFrame& f : can::EncodePoseClassic(layout, PoseOf(k))) frames.push_back(f);
      const Clock::time_point t0 = Clock::now();
      send_late_us.push_back(Us(t0 - (start + k * kPeriod)));
      sent[static_cast<std::size_t>(k)].store(t0.time_since_epoch().count());
      send_all(frames);
    }
    std::this_thread::sleep_for(milliseconds(50));  // the last set's way through
    stop = true;
    reader.join();

    // A sample the reader never saw as the newest was fed in the same Poll as a later one that
    // overtook it (the reader was late by a period or more): its state was visible when that
    // Poll returned, which is when the first later sample was seen. None seen later: lost.
    auto latencies = [&](const std::vector<std::int64_t>& seen, std::size_t& overtaken,
                         std::size_t& lost) {
      std::vector<double> out;
      overtaken = lost = 0;
      std::int64_t next_seen = 0;
      for (long k = n; k >= 1; --k) {
        const auto i = static_cast<std::size_t>(k);
        if (seen[i] != 0) {
          next_seen = seen[i];
        } else if (next_seen != 0) {
          ++overtaken;
        } else {
          ++lost;
          continue;
        }
        out.push_back(static_cast<double>(next_seen - sent[i].load()) / 1000.0);
      }
      return out;
    };
    std::size_t pose_overtaken = 0, pose_lost = 0, force_overtaken = 0, force_lost = 0;
    const std::vector<double> pose = latencies(pose_seen, pose_overtaken, pose_lost);
    const std::vector<double> force = latencies(force_seen, force_overtaken, force_lost);
    std::vector<double> stamp;
    for (double us : stamp_us) {
      if (!std::isnan(us)) stamp.push_back(us);
    }
    const can::CanLinkStatus s = link.status();
    state.counters["samples"] = static_cast<double>(n);
    state.counters["pose_p50_us"] = Percentile(pose, 0.50);
    state.counters["pose_p99_us"] = Percentile(pose, 0.99);
    state.counters["pose_max_us"] = Max(pose);
    state.counters["force_p50_us"] = Percentile(force, 0.50);
    state.counters["force_p99_us"] = Percentile(force, 0.99);
    state.counters["force_max_us"] = Max(force);
    // The sample's own `received` stamp against the send: what the live dwell is taken from.
    state.counters["stamp_p99_us"] = Percentile(stamp, 0.99);
    state.counters["pose_overtaken"] = static_cast<double>(pose_overtaken);
    state.counters["lost"] = static_cast<double>(pose_lost + force_lost);
    // How late the sender woke for its 4 ms slots: the machine's scheduling noise in this run.
    state.counters["send_late_p99_us"] = Percentile(send_late_us, 0.99);
    state.counters["frames_dropped"] =
        static_cast<double>(s.frames.bad_length + s.frames.bad_crc + s.frames.bad_counter +
                            s.frames.bad_value + s.frames.incomplete_poses + s.bus.dropped);
    state.counters["send_errors"] = static_cast<double>(send_errors);
    link.Stop();
  }
}
BENCHMARK_CAPTURE(BM_FrameToState, loopback, BusKind::kLoopback)
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FrameToState, cannelloni_flushed, BusKind::kCannelloniFlush)
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FrameToState, cannelloni_batched_1ms, BusKind::kCannelloniBatched)
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);

// ---------------------------------------------------------------------------------------------
// The 250 Hz Modbus poll.

modbus::FieldConfig Field(const char* name, int offset, modbus::WordOrder order, const char* unit) {
  modbus::FieldConfig f;
  f.name = name;
  f.offset = offset;
  f.type = modbus::ValueType::kFloat32;
  f.word_order = order;
  f.unit = unit;
  return f;
}

// A robot controller's map: the tool pose (x, y, z in mm, then qw, qx, qy, qz) as float32 ABCD
// in holding registers 0..13, the wheel force (fx, fy, fz in N) as float32 CDAB (a PLC's word
// swap) in input registers 100..105: two requests a cycle.
constexpr int kPoseAddress = 0;
constexpr int kForceAddress = 100;

modbus::PollerConfig RobotMap(int port) {
  modbus::PollerConfig c;
  c.host = "127.0.0.1";
  c.port = port;
  c.rate_hz = 250;
  modbus::BlockConfig pose;
  pose.start_address = kPoseAddress;
  pose.count = 14;
  pose.function = modbus::RegisterFunction::kHolding;
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz"};
  for (int i = 0; i < 7; ++i) {
    pose.fields.push_back(Field(names[i], 2 * i, modbus::WordOrder::kABCD, i < 3 ? "mm" : ""));
  }
  modbus::BlockConfig force;
  force.start_address = kForceAddress;
  force.count = 6;
  force.function = modbus::RegisterFunction::kInput;
  force.fields = {Field("fx", 0, modbus::WordOrder::kCDAB, "N"),
                  Field("fy", 2, modbus::WordOrder::kCDAB, "N"),
                  Field("fz", 4, modbus::WordOrder::kCDAB, "N")};
  c.blocks = {pose, force};
  return c;  // the default timeouts (50 ms response, 20 ms byte), backoff and 5 stale periods
}

// Generation g of the robot's registers (14 pose, 6 force): the tool moving along x and turning
// about z, the force wavering around 20 N.
void WriteRobot(std::uint16_t* pose_regs, std::uint16_t* force_regs, std::uint64_t g) {
  const double a = 1e-3 * static_cast<double>(g);
  const float pose[7] = {static_cast<float>(0.05 * static_cast<double>(g % 100000)),
                         250.0f,
                         400.0f,
                         static_cast<float>(std::cos(a / 2)),
                         0.0f,
                         0.0f,
                         static_cast<float>(std::sin(a / 2))};
  for (int i = 0; i < 7; ++i) {
    modbus::EncodeFloat32(pose[i], modbus::WordOrder::kABCD, {pose_regs + 2 * i, 2});
  }
  const float force[3] = {0.5f, -0.3f, static_cast<float>(20.0 + 0.1 * std::sin(a))};
  for (int i = 0; i < 3; ++i) {
    modbus::EncodeFloat32(force[i], modbus::WordOrder::kCDAB, {force_regs + 2 * i, 2});
  }
}

void BM_ModbusPoll250Hz(benchmark::State& state) {
  const RealTimeGuard rt;
  state.counters["rt"] = rt.active() ? 1 : 0;
  spdlog::set_level(spdlog::level::warn);
  const double seconds = EnvDouble("SURFGRIND_BENCH_POLL_S", 60.0);
  for (auto _ : state) {
    std::unique_ptr<modbus::testing::TestServer> server;
    try {
      server = std::make_unique<modbus::testing::TestServer>();
    } catch (const std::exception& e) {
      state.SkipWithError(e.what());
      return;
    }
    std::uint64_t generation = 0;
    // New values after every answered request, as a controller's registers move.
    server->SetAfterReply([&](modbus_mapping_t* mb) {
      WriteRobot(mb->tab_registers + kPoseAddress, mb->tab_input_registers + kForceAddress,
                 ++generation);
    });
    {
      std::vector<std::uint16_t> pose(14), force(6);
      WriteRobot(pose.data(), force.data(), 0);
      server->SetHolding(kPoseAddress, pose);
      server->SetInput(kForceAddress, force);
    }
    modbus::ModbusPoller poller(RobotMap(server->port()));
    poller.Start();
    // The window starts at the first snapshot: connecting is not part of the sustained poll.
    auto first = poller.WaitForNewer(0, milliseconds(5000));
    if (!first) {
      poller.Stop();
      state.SkipWithError(("no first snapshot: " + poller.status().detail).c_str());
      return;
    }
    const modbus::PollerStatus before = poller.status();
    const Clock::time_point end = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                                     std::chrono::duration<double>(seconds));
    std::uint64_t seq = first->sequence;
    Clock::time_point last_stamp = first->stamp;
    std::vector<double> interval_us;
    interval_us.reserve(static_cast<std::size_t>(seconds * 250 + 100));
    std::uint64_t observer_gaps = 0;  // snapshots overwritten before this thread saw them
    // SURFGRIND_BENCH_POLL_CSV=DIR: each snapshot seen, in DIR/poll.csv.
    std::unique_ptr<std::FILE, int (*)(std::FILE*)> csv(nullptr, &std::fclose);
    if (const char* dir = std::getenv("SURFGRIND_BENCH_POLL_CSV"); dir != nullptr && *dir) {
      csv.reset(std::fopen((std::string(dir) + "/poll.csv").c_str(), "w"));
      if (csv) std::fprintf(csv.get(), "sequence,stamp_us,interval_us,missed_cycles\n");
    }
    while (Clock::now() < end) {
      const auto snap = poller.WaitForNewer(seq, milliseconds(100));
      if (!snap) continue;  // a stall; the poller's counters say what happened
      if (snap->sequence == seq + 1) {
        interval_us.push_back(Us(snap->stamp - last_stamp));
      } else {
        observer_gaps += snap->sequence - seq - 1;
      }
      if (csv) {
        std::fprintf(
            csv.get(), "%llu,%.1f,%.1f,%llu\n", static_cast<unsigned long long>(snap->sequence),
            Us(snap->stamp - first->stamp),
            snap->sequence == seq + 1 ? Us(snap->stamp - last_stamp) : -1.0,
            static_cast<unsigned long long>(poller.status().missed_cycles - before.missed_cycles));
      }
      seq = snap->sequence;
      last_stamp = snap->stamp;
    }
    const modbus::PollerStatus after = poller.status();
    poller.Stop();
    server->Stop();

    if (after.errors > before.errors) state.SetLabel("last error: " + after.last_error);
    state.counters["seconds"] = seconds;
    state.counters["polls"] = static_cast<double>(after.polls - before.polls);
    state.counters["snapshots"] = static_cast<double>(after.sequence - before.sequence);
    state.counters["missed_cycles"] =
        static_cast<double>(after.missed_cycles - before.missed_cycles);
    state.counters["errors"] = static_cast<double>(after.errors - before.errors);
    state.counters["reconnects"] = static_cast<double>(after.reconnects - before.reconnects);
    state.counters["observer_gaps"] = static_cast<double>(observer_gaps);
    state.counters["interval_p50_us"] = Percentile(interval_us, 0.50);
    state.counters["interval_min_us"] =
        interval_us.empty() ? NAN : *std::min_element(interval_us.begin(), interval_us.end());
    state.counters["jitter_p99_us"] = Percentile(interval_us, 0.99) - kPeriodUs;
    state.counters["jitter_max_us"] = Max(interval_us) - kPeriodUs;
    // Intervals of 1.5 periods or more: a cycle that started late or did not happen.
    std::size_t late = 0;
    for (double us : interval_us) late += us >= 1.5 * kPeriodUs ? 1 : 0;
    state.counters["intervals_over_6ms"] = static_cast<double>(late);
  }
}
BENCHMARK(BM_ModbusPoll250Hz)->Iterations(1)->UseRealTime()->Unit(benchmark::kMillisecond);

// ---------------------------------------------------------------------------------------------
// Live simulation at 250 Hz.

struct FaucetModel {
  service::JobFile file;
  std::size_t patch_count = 0;
  std::shared_ptr<const sim::WorkpieceModel> model;
};

// The faucet's model, built once for both contact models (the model does not depend on them).
const FaucetModel& Faucet() {
  static const FaucetModel faucet = [] {
    FaucetModel f;
    f.file = service::LoadJobFile(std::filesystem::path(SURFGRIND_SOURCE_DIR) /
                                  "examples/faucet_pass.json");
    const service::WorkpieceInputs in =
        service::WorkpieceFromProto(f.file.job.workpiece(), f.file.base_dir);
    f.patch_count = in.patches.size();
    f.model = service::BuildModel(in);
    return f;
  }();
  return faucet;
}

Eigen::Isometry3d FrameOf(const sim::ContactPoint& cp) {
  Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
  X.linear() = cp.q_WC.toRotationMatrix();
  X.translation() = cp.p_WC;
  return X;
}

struct LiveSample {
  Eigen::Isometry3d X_BT;  // what the controller reports
  double force_n = 0;
  double dt_s = 0;
};

// The program sampled as surfgrind-rig samples it: at time t the contact point whose stretch of
// the path (its dwell) holds t, the last sample exactly at the end; the dt is the time since the
// previous sample (0 for the first), as LiveRunner takes it from the stamps.
std::vector<LiveSample> SampleAt250Hz(const std::vector<sim::ContactPoint>& points,
                                      const live::CellCalibration& cal, double limit_s) {
  std::vector<double> end_s(points.size());
  double t_end = 0;
  for (std::size_t i = 0; i < points.size(); ++i) end_s[i] = t_end += points[i].dwell_s;
  if (limit_s > 0) t_end = std::min(t_end, limit_s);
  const double period_s = 1.0 / 250.0;
  std::vector<LiveSample> out;
  std::size_t cursor = 0;
  double prev = 0;
  for (std::uint64_t k = 0;; ++k) {
    const double t_s = std::min(static_cast<double>(k) * period_s, t_end);
    while (cursor + 1 < points.size() && end_s[cursor] < t_s) ++cursor;
    const sim::ContactPoint& cp = points[cursor];
    out.push_back({live::ToolPoseFor(cal, FrameOf(cp)), cp.force_n, k == 0 ? 0.0 : t_s - prev});
    prev = t_s;
    if (t_s >= t_end) break;
  }
  return out;
}

void BM_LiveUpdate(benchmark::State& state, v1::ContactModel contact_model) {
  spdlog::set_level(spdlog::level::warn);
  const double limit_s = EnvDouble("SURFGRIND_BENCH_LIVE_S", 0.0);
  const bool paced = EnvDouble("SURFGRIND_BENCH_LIVE_PACED", 0.0) > 0;
  std::optional<service::PreparedSimulation> plan;
  const FaucetModel* faucet = nullptr;
  try {
    faucet = &Faucet();
    v1::Job job = faucet->file.job;
    job.mutable_cell()->mutable_wheel()->set_contact_model(contact_model);
    plan =
        service::PrepareSimulation(job, *faucet->model, faucet->patch_count, faucet->file.base_dir);
  } catch (const std::exception& e) {
    state.SkipWithError(e.what());
    return;
  }
  // A cell where the robot holds the part against a fixed wheel, with non-trivial transforms,
  // so each update maps the measured pose through the calibration as LiveRunner does.
  live::CellCalibration cal;
  cal.mount = live::Mount::kPartOnRobot;
  cal.X_TW = Eigen::Translation3d(0, 0, 120) * Eigen::AngleAxisd(0.3, Eigen::Vector3d::UnitX());
  cal.X_BC =
      Eigen::Translation3d(900, -150, 600) * Eigen::AngleAxisd(1.2, Eigen::Vector3d::UnitZ());
  const std::vector<LiveSample> samples = SampleAt250Hz(plan->points, cal, limit_s);

  for (auto _ : state) {
    live::LiveSimulation live(*faucet->model, *plan);
    std::vector<double> cost_us, cpu_us, assessed_us;
    cost_us.reserve(samples.size());
    cpu_us.reserve(samples.size());
    double removed = 0;
    // SURFGRIND_BENCH_LIVE_CSV=DIR: each update's cost in DIR/live_<model>.csv.
    std::unique_ptr<std::FILE, int (*)(std::FILE*)> csv(nullptr, &std::fclose);
    if (const char* dir = std::getenv("SURFGRIND_BENCH_LIVE_CSV"); dir != nullptr && *dir) {
      const std::string path =
          std::string(dir) + "/live_" + v1::ContactModel_Name(contact_model) + ".csv";
      csv.reset(std::fopen(path.c_str(), "w"));
      if (csv) {
        std::fprintf(csv.get(), "update,planned_point,assessed,wall_us,cpu_us,iterations\n");
      }
    }
    const Clock::time_point start = Clock::now() + milliseconds(10);
    for (std::size_t k = 0; k < samples.size(); ++k) {
      if (paced) std::this_thread::sleep_until(start + static_cast<long>(k) * kPeriod);
      const LiveSample& s = samples[k];
      const double c0 = ThreadCpuUs();
      const auto t0 = Clock::now();
      const live::LiveUpdate u = live.Feed(live::ContactFrameOf(cal, s.X_BT), s.force_n, s.dt_s);
      const double us = Us(Clock::now() - t0);
      cpu_us.push_back(ThreadCpuUs() - c0);
      cost_us.push_back(us);
      if (u.assessed) assessed_us.push_back(us);
      removed = u.total_removed_mm3;
      if (csv) {
        std::fprintf(csv.get(), "%zu,%d,%d,%.1f,%.1f,%d\n", k, u.planned_point, u.assessed ? 1 : 0,
                     us, cpu_us.back(), u.solver_iterations);
      }
    }
    std::size_t over = 0;
    for (double us : cost_us) over += us > kPeriodUs ? 1 : 0;
    const double p99 = Percentile(cost_us, 0.99);
    state.counters["surfels"] = static_cast<double>(faucet->model->size());
    state.counters["updates"] = static_cast<double>(cost_us.size());
    state.counters["program_s"] = static_cast<double>(cost_us.size() - 1) / 250.0;
    state.counters["mean_us"] = Mean(cost_us);
    state.counters["p50_us"] = Percentile(cost_us, 0.50);
    state.counters["p99_us"] = p99;
    state.counters["max_us"] = Max(cost_us);
    state.counters["over_4ms"] = static_cast<double>(over);
    state.counters["over_4ms_frac"] =
        static_cast<double>(over) / static_cast<double>(cost_us.size());
    state.counters["budget_p99_pct"] = 100.0 * p99 / kPeriodUs;
    // The same updates in this thread's CPU time: the update's own work, without preemption.
    state.counters["cpu_mean_us"] = Mean(cpu_us);
    state.counters["cpu_p99_us"] = Percentile(cpu_us, 0.99);
    state.counters["cpu_max_us"] = Max(cpu_us);
    std::size_t cpu_over = 0;
    for (double us : cpu_us) cpu_over += us > kPeriodUs ? 1 : 0;
    state.counters["cpu_over_4ms"] = static_cast<double>(cpu_over);
    // Every 25th update also assesses the toleranced surfels (LiveBands::assess_every).
    state.counters["assess_p50_us"] = Percentile(assessed_us, 0.50);
    state.counters["assess_max_us"] = Max(assessed_us);
    state.counters["removed_mm3"] = removed;
  }
}
BENCHMARK_CAPTURE(BM_LiveUpdate, WINKLER, v1::WINKLER)
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_LiveUpdate, ELASTIC_LAYER, v1::ELASTIC_LAYER)
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace surfgrind

BENCHMARK_MAIN();
