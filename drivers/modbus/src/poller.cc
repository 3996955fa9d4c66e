#include "surfgrind/drivers/modbus/poller.h"

#include <arpa/inet.h>
#include <modbus/modbus.h>
#include <pthread.h>
#include <sched.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <set>

#include "surfgrind/drivers/modbus/bus_error.h"

namespace surfgrind::drivers::modbus {
namespace {

using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

[[noreturn]] void FailConfig(const std::string& field, const std::string& why) {
  throw BusError(BusErrorCode::kInvalidConfig, "modbus." + field + ": " + why);
}

void CheckMs(const std::string& field, milliseconds value, long min, long max) {
  if (value.count() < min || value.count() > max) {
    FailConfig(field, std::to_string(value.count()) + " ms is outside " + std::to_string(min) +
                          ".." + std::to_string(max) + " ms");
  }
}

constexpr const char* kPoseNames[7] = {"x", "y", "z", "qw", "qx", "qy", "qz"};

struct FieldRef {
  std::size_t block;
  std::size_t field;
};

// An errno from a Modbus exception response: the device answered, so the link is fine.
bool IsDeviceException(int err) { return err >= EMBXILFUN && err <= EMBXGTAR; }

void SetTimeout(modbus_t* ctx, milliseconds t,
                int (*set)(modbus_t*, std::uint32_t, std::uint32_t)) {
  const auto us = std::chrono::duration_cast<std::chrono::microseconds>(t).count();
  set(ctx, static_cast<std::uint32_t>(us / 1000000), static_cast<std::uint32_t>(us % 1000000));
}

}  // namespace

void PollerConfig::Validate() const {
  if (transport == Transport::kTcp) {
    in_addr addr{};
    if (inet_pton(AF_INET, host.c_str(), &addr) != 1) {
      FailConfig("host", "'" + host + "' is not an IPv4 address");
    }
    if (port < 1 || port > 65535) FailConfig("port", std::to_string(port) + " is outside 1..65535");
    if (unit_id < 0 || unit_id > 255) {
      FailConfig("unit_id", std::to_string(unit_id) + " is outside 0..255");
    }
  } else {
    if (device.empty()) FailConfig("device", "empty: RTU needs a serial device (/dev/ttyUSB0)");
    if (baud <= 0) FailConfig("baud", std::to_string(baud) + " is not a positive baud rate");
    if (parity != 'N' && parity != 'E' && parity != 'O') {
      FailConfig("parity", std::string("'") + parity + "' is not N, E or O");
    }
    if (data_bits < 5 || data_bits > 8) {
      FailConfig("data_bits", std::to_string(data_bits) + " is outside 5..8");
    }
    if (stop_bits != 1 && stop_bits != 2) {
      FailConfig("stop_bits", std::to_string(stop_bits) + " is not 1 or 2");
    }
    if (unit_id < 1 || unit_id > 247) {
      FailConfig("unit_id", std::to_string(unit_id) + " is outside 1..247 (RTU)");
    }
  }
  if (!std::isfinite(rate_hz) || rate_hz <= 0.0 || rate_hz > 250.0) {
    FailConfig("rate_hz", FormatNumber(rate_hz) + " is outside (0, 250] Hz");
  }
  CheckMs("response_timeout", response_timeout, 1, 10000);
  CheckMs("byte_timeout", byte_timeout, 1, 10000);
  CheckMs("reconnect_min", reconnect_min, 1, 60000);
  CheckMs("reconnect_max", reconnect_max, reconnect_min.count(), 600000);
  if (stale_periods < 1 || stale_periods > 1000) {
    FailConfig("stale_periods", std::to_string(stale_periods) + " is outside 1..1000");
  }
  if (realtime_priority < 0 || realtime_priority > 99) {
    FailConfig("realtime_priority",
               std::to_string(realtime_priority) +
                   " is outside 0..99 (0: normal priority, 1..99: SCHED_FIFO)");
  }
  if (blocks.empty()) FailConfig("blocks", "empty: nothing to poll");
  std::set<std::string> seen;
  for (std::size_t b = 0; b < blocks.size(); ++b) {
    const std::string path = "modbus.blocks[" + std::to_string(b) + "]";
    blocks[b].Validate(path);
    for (std::size_t f = 0; f < blocks[b].fields.size(); ++f) {
      if (!seen.insert(blocks[b].fields[f].name).second) {
        throw BusError(BusErrorCode::kInvalidConfig, path + ".fields[" + std::to_string(f) +
                                                         "].name: '" + blocks[b].fields[f].name +
                                                         "' is already used by another block");
      }
    }
  }
  auto find = [&](std::string_view name) -> std::optional<FieldRef> {
    for (std::size_t b = 0; b < blocks.size(); ++b) {
      for (std::size_t f = 0; f < blocks[b].fields.size(); ++f) {
        if (blocks[b].fields[f].name == name) return FieldRef{b, f};
      }
    }
    return std::nullopt;
  };
  auto path_of = [](const FieldRef& r) {
    return "modbus.blocks[" + std::to_string(r.block) + "].fields[" + std::to_string(r.field) + "]";
  };
  // Fields of one quantity must come from one read, or a pose could mix two instants.
  auto check_group = [&](const std::vector<std::string>& names, const char* what, const char* unit,
                         std::size_t with_unit) {
    std::optional<FieldRef> first;
    for (std::size_t i = 0; i < names.size(); ++i) {
      const auto r = find(names[i]);
      if (!r) continue;
      const FieldConfig& fc = blocks[r->block].fields[r->field];
      if (i < with_unit && fc.unit != unit) {
        throw BusError(BusErrorCode::kInvalidConfig, path_of(*r) + ".unit: '" + fc.unit + "' for " +
                                                         what + " field '" + names[i] +
                                                         "', expected '" + unit + "'");
      }
      if (!first) {
        first = r;
      } else if (first->block != r->block) {
        throw BusError(BusErrorCode::kInvalidConfig,
                       path_of(*r) + ": " + what + " field '" + names[i] + "' is in blocks[" +
                           std::to_string(r->block) + "] but '" +
                           blocks[first->block].fields[first->field].name + "' in blocks[" +
                           std::to_string(first->block) + "]: a " + what +
                           " must be read in one request");
      }
    }
  };
  int pose_found = 0;
  std::string missing;
  for (const char* n : kPoseNames) {
    if (find(n)) {
      ++pose_found;
    } else {
      missing += missing.empty() ? n : std::string(", ") + n;
    }
  }
  if (pose_found != 0 && pose_found != 7) {
    FailConfig("blocks", "a pose needs x, y, z, qw, qx, qy, qz; missing " + missing);
  }
  if (pose_found == 7) check_group({"x", "y", "z", "qw", "qx", "qy", "qz"}, "pose", "mm", 3);
  if (!find("fz") && (find("fx") || find("fy"))) {
    FailConfig("blocks", "fx or fy without fz: a force needs its normal component fz");
  }
  if (find("fx").has_value() != find("fy").has_value()) {
    FailConfig("blocks", "fx and fy come together (the tangential force has two components)");
  }
  if (find("fz")) check_group({"fz", "fx", "fy"}, "force", "N", 3);
}

struct ModbusPoller::Context {
  modbus_t* ctx = nullptr;
  ~Context() {
    if (ctx != nullptr) {
      modbus_close(ctx);
      modbus_free(ctx);
    }
  }
};

ModbusPoller::ModbusPoller(PollerConfig config)
    : config_(std::move(config)),
      period_(std::chrono::duration_cast<std::chrono::nanoseconds>(
          std::chrono::duration<double>(1.0 / config_.rate_hz))) {
  config_.Validate();
  for (const BlockConfig& b : config_.blocks) {
    for (const FieldConfig& f : b.fields) names_.push_back(f.name);
  }
  has_pose_ = FieldIndex("x").has_value();
  if (has_pose_) {
    for (int i = 0; i < 7; ++i) pose_index_[i] = *FieldIndex(kPoseNames[i]);
  }
  fz_index_ = FieldIndex("fz");
  fx_index_ = FieldIndex("fx");
  fy_index_ = FieldIndex("fy");
  has_force_ = fz_index_.has_value();
}

ModbusPoller::~ModbusPoller() { Stop(); }

std::optional<std::size_t> ModbusPoller::FieldIndex(std::string_view name) const {
  const auto it = std::find(names_.begin(), names_.end(), name);
  if (it == names_.end()) return std::nullopt;
  return static_cast<std::size_t>(it - names_.begin());
}

void ModbusPoller::Start() {
  {
    const std::lock_guard lock(mu_);
    if (started_) throw BusError(BusErrorCode::kRefused, "modbus: poller already started");
  }
  auto ctx = std::make_unique<Context>();
  if (config_.transport == Transport::kTcp) {
    ctx->ctx = modbus_new_tcp(config_.host.c_str(), config_.port);
  } else {
    ctx->ctx = modbus_new_rtu(config_.device.c_str(), config_.baud, config_.parity,
                              config_.data_bits, config_.stop_bits);
  }
  if (ctx->ctx == nullptr) {
    throw BusError(BusErrorCode::kUnavailable,
                   std::string("modbus: cannot create the context: ") + modbus_strerror(errno));
  }
  modbus_set_slave(ctx->ctx, config_.unit_id);
  // We reconnect ourselves, with backoff: RECOVERY_LINK would sleep and retry inside a request.
  modbus_set_error_recovery(ctx->ctx, MODBUS_ERROR_RECOVERY_NONE);
  SetTimeout(ctx->ctx, config_.response_timeout, &modbus_set_response_timeout);
  SetTimeout(ctx->ctx, config_.byte_timeout, &modbus_set_byte_timeout);
  ctx_ = std::move(ctx);
  {
    const std::lock_guard lock(mu_);
    started_ = true;
    stop_ = false;
    started_at_ = Clock::now();
    counters_.realtime = false;  // the new thread asks again
    realtime_refused_.clear();
  }
  thread_ = std::thread([this] { Run(); });
}

void ModbusPoller::Stop() {
  {
    const std::lock_guard lock(mu_);
    if (!started_) return;
    stop_ = true;
  }
  cv_.notify_all();
  thread_.join();
  ctx_.reset();
  const std::lock_guard lock(mu_);
  started_ = false;
  counters_.connected = false;
}

void ModbusPoller::Run() {
  if (config_.realtime_priority > 0) {
    // 250 Hz on a loaded host wants real-time scheduling; without the privilege the poller still
    // works, only with the wake-up latency of a normal thread.
    sched_param param{};
    param.sched_priority = config_.realtime_priority;
    const int err = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param);
    const std::lock_guard lock(mu_);
    if (err == 0) {
      counters_.realtime = true;
    } else {
      realtime_refused_ = "SCHED_FIFO priority " + std::to_string(config_.realtime_priority) +
                          " refused (" + std::strerror(err) +
                          "; needs CAP_SYS_NICE or LimitRTPRIO=), polling at normal priority";
      spdlog::warn("modbus: {}", realtime_refused_);
    }
  }
  modbus_t* ctx = ctx_->ctx;
  std::vector<std::uint16_t> regs(kMaxReadRegisters);
  std::vector<double> values(names_.size());
  bool connected = false;
  bool connected_once = false;
  milliseconds backoff = config_.reconnect_min;
  auto fail = [&](const std::string& what) {
    const std::lock_guard lock(mu_);
    ++counters_.errors;
    counters_.last_error = what;
  };
  // Sleeps until `t` or Stop(); false when stopping.
  auto sleep_until = [&](Clock::time_point t) {
    std::unique_lock lock(mu_);
    return !cv_.wait_until(lock, t, [&] { return stop_; });
  };

  Clock::time_point next = Clock::now();
  while (true) {
    {
      const std::lock_guard lock(mu_);
      if (stop_) break;
    }
    if (!connected) {
      if (modbus_connect(ctx) != 0) {
        fail(std::string("connect: ") + modbus_strerror(errno));
        if (!sleep_until(Clock::now() + backoff)) break;
        backoff = std::min(backoff * 2, config_.reconnect_max);
        continue;
      }
      if (config_.transport == Transport::kRtu && config_.rs485) {
        modbus_rtu_set_serial_mode(ctx, MODBUS_RTU_RS485);
      }
      connected = true;
      backoff = config_.reconnect_min;
      {
        const std::lock_guard lock(mu_);
        counters_.connected = true;
        if (connected_once) ++counters_.reconnects;
      }
      if (connected_once) spdlog::info("modbus: reconnected to the device");
      connected_once = true;
      next = Clock::now();  // a fresh schedule: the time spent away is not "missed cycles"
    }

    // Each block in one request: a value can never be torn across two reads.
    bool ok = true;
    for (const BlockConfig& block : config_.blocks) {
      const int rc =
          block.function == RegisterFunction::kHolding
              ? modbus_read_registers(ctx, block.start_address, block.count, regs.data())
              : modbus_read_input_registers(ctx, block.start_address, block.count, regs.data());
      if (rc != block.count) {
        const int err = rc < 0 ? errno : EMBBADDATA;
        fail(std::string("read ") + RegisterFunctionName(block.function) + " " +
             std::to_string(block.start_address) + "+" + std::to_string(block.count) + ": " +
             modbus_strerror(err));
        ok = false;
        if (!IsDeviceException(err)) {
          // A timeout or a broken link: a late response could still arrive and be taken for the
          // next one, so start over on a fresh connection.
          modbus_close(ctx);
          connected = false;
          const std::lock_guard lock(mu_);
          counters_.connected = false;
        }
        break;
      }
      const std::size_t base = static_cast<std::size_t>(&block - config_.blocks.data());
      std::size_t index = 0;
      for (std::size_t b = 0; b < base; ++b) index += config_.blocks[b].fields.size();
      for (const FieldConfig& f : block.fields) {
        values[index++] = DecodeField(f, {regs.data(), static_cast<std::size_t>(block.count)});
      }
    }
    if (ok) {
      if (const auto bad = CheckValues(values)) {
        fail(*bad);
        ok = false;
      }
    }
    const Clock::time_point now = Clock::now();
    {
      const std::lock_guard lock(mu_);
      ++counters_.polls;
      if (ok) {
        PollSnapshot snap;
        snap.sequence = latest_ ? latest_->sequence + 1 : 1;
        snap.stamp = now;
        snap.values = values;
        latest_ = std::move(snap);
        last_success_ = now;
      }
    }
    if (ok) cv_.notify_all();
    if (!connected) {
      if (!sleep_until(Clock::now() + backoff)) break;
      continue;
    }
    // Absolute deadlines, so the rate does not drift by the time each cycle takes; cycles whose
    // deadline passed while polling are skipped and counted, never run in a burst.
    next += period_;
    if (now >= next) {
      const auto behind = (now - next) / period_ + 1;
      next += behind * period_;
      const std::lock_guard lock(mu_);
      counters_.missed_cycles += static_cast<std::uint64_t>(behind);
    }
    if (!sleep_until(next)) break;
  }
  if (connected) modbus_close(ctx);
}

bool ModbusPoller::StaleLocked(Clock::time_point now) const {
  return !last_success_ || now - *last_success_ > period_ * config_.stale_periods;
}

PollerStatus ModbusPoller::status() const {
  const std::lock_guard lock(mu_);
  PollerStatus s = counters_;
  const auto now = Clock::now();
  s.stale = StaleLocked(now);
  s.sequence = latest_ ? latest_->sequence : 0;
  if (!started_) {
    s.state = LinkState::kUnconfigured;
    s.detail = "not started";
  } else if (s.stale) {
    s.state = LinkState::kFault;
    const auto limit_ms =
        std::chrono::duration_cast<milliseconds>(period_ * config_.stale_periods).count();
    s.detail =
        last_success_
            ? "stale: no successful poll for " +
                  std::to_string(
                      std::chrono::duration_cast<milliseconds>(now - *last_success_).count()) +
                  " ms (limit " + std::to_string(limit_ms) + " ms)"
            : "stale: no successful poll yet";
    if (!s.last_error.empty()) s.detail += "; last error: " + s.last_error;
  } else {
    s.state = LinkState::kMonitoring;
    s.detail = realtime_refused_;
  }
  return s;
}

std::optional<PollSnapshot> ModbusPoller::Latest() const {
  const std::lock_guard lock(mu_);
  return latest_;
}

std::optional<PollSnapshot> ModbusPoller::WaitForNewer(std::uint64_t after_sequence,
                                                       milliseconds timeout) const {
  std::unique_lock lock(mu_);
  cv_.wait_for(lock, timeout, [&] { return latest_ && latest_->sequence > after_sequence; });
  if (latest_ && latest_->sequence > after_sequence) return latest_;
  return std::nullopt;
}

std::optional<PoseSample> ModbusPoller::LatestPose() const {
  const std::lock_guard lock(mu_);
  if (!has_pose_ || !latest_) return std::nullopt;
  const auto& v = latest_->values;
  PoseSample p;
  p.sequence = latest_->sequence;
  p.received = latest_->stamp;
  p.frame = config_.pose_frame;
  p.p_mm = {v[pose_index_[0]], v[pose_index_[1]], v[pose_index_[2]]};
  // float32 registers leave the norm off by ~1e-7: normalise (CheckValues kept out the rest).
  p.q =
      Eigen::Quaterniond(v[pose_index_[3]], v[pose_index_[4]], v[pose_index_[5]], v[pose_index_[6]])
          .normalized();
  return p;
}

std::optional<ForceSample> ModbusPoller::LatestForce() const {
  const std::lock_guard lock(mu_);
  if (!has_force_ || !latest_) return std::nullopt;
  const auto& v = latest_->values;
  ForceSample f;
  f.sequence = latest_->sequence;
  f.received = latest_->stamp;
  f.normal_n = v[*fz_index_];
  if (fx_index_) f.xyz_n = Eigen::Vector3d(v[*fx_index_], v[*fy_index_], v[*fz_index_]);
  return f;
}

std::string ModbusPoller::name() const {
  return config_.transport == Transport::kTcp ? "modbus-tcp" : "modbus-rtu";
}

LinkState ModbusPoller::pose_state() const {
  return has_pose_ ? status().state : LinkState::kUnconfigured;
}

LinkState ModbusPoller::force_state() const {
  return has_force_ ? status().state : LinkState::kUnconfigured;
}

std::optional<std::string> ModbusPoller::CheckValues(const std::vector<double>& v) const {
  if (!has_pose_) return std::nullopt;
  for (int i = 0; i < 7; ++i) {
    if (!std::isfinite(v[pose_index_[i]])) {
      return std::string("pose field '") + kPoseNames[i] + "' is " +
             FormatNumber(v[pose_index_[i]]);
    }
  }
  const double norm =
      Eigen::Vector4d(v[pose_index_[3]], v[pose_index_[4]], v[pose_index_[5]], v[pose_index_[6]])
          .norm();
  if (std::abs(norm - 1.0) > 1e-3) {
    return "pose quaternion has norm " + FormatNumber(norm) + ", expected 1 +- 0.001";
  }
  return std::nullopt;
}

}  // namespace surfgrind::drivers::modbus
