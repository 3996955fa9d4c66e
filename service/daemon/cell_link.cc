#include "daemon/cell_link.h"

#include <spdlog/spdlog.h>

#include <atomic>
#include <chrono>
#include <cstdint>
#include <thread>
#include <utility>

#include "surfgrind/config/modbus.h"
#include "surfgrind/drivers/bus_error.h"
#include "surfgrind/drivers/can/can_link.h"
#include "surfgrind/drivers/can/cannelloni_bus.h"
#include "surfgrind/drivers/modbus/poller.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::daemon {
namespace {

// A bus's refusal as the daemon's error: a config the bus refuses is the config's fault (fix the
// file), a socket it cannot bind or a file it cannot read is not.
[[noreturn]] void ThrowOpenError(const config::DaemonConfig& c, const drivers::BusError& e) {
  throw Error(e.code() == drivers::BusErrorCode::kInvalidConfig ? ErrorCode::kInvalidArgument
                                                                : ErrorCode::kUnavailable,
              c.origins.Where("cell_link.kind"),
              std::string("cannot open the cell link: ") + e.what());
}

drivers::can::CanLinkConfig CanLinkConfigOf(const config::DaemonConfig& c) {
  drivers::can::CanLinkConfig l;
  l.bus.kind = c.cell_link_kind;
  l.bus.channel = c.cell_link_channel;
  l.bus.local_address = c.cell_link_local_address;
  l.bus.local_port = static_cast<std::uint16_t>(c.cell_link_local_port);
  l.bus.remote_address = c.cell_link_remote_address;
  l.bus.remote_port = static_cast<std::uint16_t>(c.cell_link_remote_port);
  l.bus.log_file = c.cell_link_file;
  l.layout.base_id = static_cast<std::uint32_t>(c.cell_link_base_id);
  l.layout.extended = c.cell_link_extended_ids;
  l.layout.max_counter_step = c.cell_link_max_counter_step;
  return l;
}

// A CAN link and the thread that reads its bus, from start to shutdown.
class CanCellLink final : public CellLinkRunner {
 public:
  explicit CanCellLink(const config::DaemonConfig& c) {
    try {
      link_ = drivers::can::MakeCanLink(CanLinkConfigOf(c));
    } catch (const drivers::BusError& e) {
      ThrowOpenError(c, e);
    }
    link_->Start();
    link_->Arm();  // started, so it cannot refuse
    if (auto* udp = dynamic_cast<drivers::can::CannelloniBus*>(&link_->bus())) {
      port_ = udp->local_port();
    }
    reader_ = std::thread([this] {
      while (!stop_) link_->Poll(std::chrono::milliseconds(10));
    });
    spdlog::info("cell link: {} ({}), frames from base id 0x{:X}{}", link_->bus().name(),
                 drivers::LinkStateName(link_->status().state), c.cell_link_base_id,
                 port_ ? fmt::format(", listening on UDP port {}", port_) : std::string());
  }
  ~CanCellLink() override {
    stop_ = true;
    if (reader_.joinable()) reader_.join();
    link_->Stop();
  }

  std::string kind() const override { return link_->name(); }
  drivers::PoseSource* poses() override { return link_.get(); }
  drivers::ForceSource* forces() override { return link_.get(); }
  int port() const override { return port_; }

  CellLinkHealth health() const override {
    const drivers::can::CanLinkStatus s = link_->status();
    CellLinkHealth h;
    h.kind = kind();
    h.state = s.state;
    h.detail = s.detail;
    h.counters = {
        {"frames", s.bus.rx_frames},
        {"tx_frames", s.bus.tx_frames},
        {"error_frames", s.bus.error_frames},
        {"bus_off", s.bus.bus_off},
        {"restarts", s.bus.restarts},
        {"dropped", s.bus.dropped},
        {"malformed", s.bus.malformed},
        {"wrong_peer", s.bus.wrong_peer},
        {"overflow", s.bus.overflow},
        {"tx_dropped", s.bus.tx_dropped},
        {"no_kernel_timestamp", s.bus.no_kernel_timestamp},
        {"poses", s.frames.poses},
        {"forces", s.frames.forces},
        {"heartbeats", s.frames.heartbeats},
        {"bad_length", s.frames.bad_length},
        {"bad_checksum", s.frames.bad_crc},
        {"bad_counter", s.frames.bad_counter},
        {"lost_messages", s.frames.lost_messages},
        {"bad_value", s.frames.bad_value},
        {"incomplete_poses", s.frames.incomplete_poses},
    };
    return h;
  }

 private:
  std::unique_ptr<drivers::can::CanLink> link_;
  int port_ = 0;
  std::atomic<bool> stop_{false};
  std::thread reader_;
};

// A Modbus poller: its own thread polls the register map and reconnects with backoff.
class ModbusCellLink final : public CellLinkRunner {
 public:
  explicit ModbusCellLink(const config::DaemonConfig& c) {
    // The config was validated; this throws only for a config built past Validate.
    const drivers::modbus::PollerConfig pc = config::ModbusPollerConfigOf(c);
    try {
      poller_ = std::make_unique<drivers::modbus::ModbusPoller>(pc);
      poller_->Start();
    } catch (const drivers::BusError& e) {
      ThrowOpenError(c, e);
    }
    const std::string where = pc.transport == drivers::modbus::Transport::kTcp
                                  ? fmt::format("{}:{}", pc.host, pc.port)
                                  : fmt::format("{} {} baud", pc.device, pc.baud);
    spdlog::info("cell link: {} {} unit {}, {} block(s) at {} Hz{}{}", poller_->name(), where,
                 pc.unit_id, pc.blocks.size(), pc.rate_hz, poller_->pose_source() ? ", pose" : "",
                 poller_->force_source() ? ", force" : "");
  }
  ~ModbusCellLink() override { poller_->Stop(); }

  std::string kind() const override { return poller_->name(); }
  drivers::PoseSource* poses() override {
    return poller_->pose_source() != nullptr ? poller_.get() : nullptr;
  }
  drivers::ForceSource* forces() override {
    return poller_->force_source() != nullptr ? poller_.get() : nullptr;
  }

  CellLinkHealth health() const override {
    const drivers::modbus::PollerStatus s = poller_->status();
    CellLinkHealth h;
    h.kind = kind();
    h.state = s.state;
    h.detail = s.detail;
    h.counters = {
        {"polls", s.polls},
        {"poll_errors", s.errors},
        {"missed_cycles", s.missed_cycles},
        {"reconnects", s.reconnects},
    };
    return h;
  }

 private:
  std::unique_ptr<drivers::modbus::ModbusPoller> poller_;
};

}  // namespace

std::unique_ptr<CellLinkRunner> CellLinkRunner::Open(const config::DaemonConfig& c) {
  const std::string& kind = c.cell_link_kind;
  if (kind == "modbus-tcp" || kind == "modbus-rtu") return std::make_unique<ModbusCellLink>(c);
  for (const std::string& can : drivers::can::KnownCanBusKinds()) {
    if (kind == can) return std::make_unique<CanCellLink>(c);
  }
  throw Error(ErrorCode::kInvalidArgument, c.origins.Where("cell_link.kind"),
              "cannot open the cell link: unknown kind \"" + kind + "\"");
}

}  // namespace surfgrind::daemon
