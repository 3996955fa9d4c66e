// [cell_link] (the Modbus kinds) and [modbus_server] as drivers::modbus configs, checked by the
// drivers' own rules and reported as config errors that name the key.
#include "surfgrind/config/modbus.h"

#include <span>
#include <string>
#include <string_view>
#include <utility>

#include "config_internal.h"
#include "surfgrind/drivers/bus_error.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::config {
namespace {

namespace mb = drivers::modbus;
using std::chrono::milliseconds;
using Rename = std::pair<std::string_view, std::string_view>;
using Renames = std::span<const Rename>;

// The config keys of the drivers' fields whose names differ (the durations carry their unit).
constexpr Rename kPollerKeys[] = {{"response_timeout", "response_timeout_ms"},
                                  {"byte_timeout", "byte_timeout_ms"},
                                  {"reconnect_min", "reconnect_min_ms"},
                                  {"reconnect_max", "reconnect_max_ms"}};
constexpr Rename kServerKeys[] = {{"heartbeat_period", "heartbeat_period_ms"},
                                  {"plc_heartbeat_period", "plc_heartbeat_period_ms"},
                                  {"frame_timeout", "frame_timeout_ms"},
                                  {"idle_timeout", "idle_timeout_ms"}};

// A driver's config error, "<driver_table>.<field path>: <why>" (e.g. "modbus.reconnect_max: 10
// ms is outside 50..600000 ms"), as the config error of the key it comes from:
// where = "<file>: <table>.<key path>", reason = <why>. A message that names no field (none of
// the drivers' does) is reported at `fallback_key`, whole.
[[noreturn]] void ThrowAsConfigError(const drivers::BusError& e, const Origins& o,
                                     std::string_view driver_table, std::string_view table,
                                     Renames renames, const std::string& fallback_key) {
  const std::string what = e.what();
  const std::string prefix = std::string(driver_table) + ".";
  const std::size_t colon = what.find(": ");
  if (what.rfind(prefix, 0) == 0 && colon != std::string::npos && colon > prefix.size()) {
    std::string path = what.substr(prefix.size(), colon - prefix.size());
    const std::string head = path.substr(0, path.find_first_of(".["));
    for (const auto& [from, to] : renames) {
      if (head == from) {
        path = std::string(to) + path.substr(head.size());
        break;
      }
    }
    ThrowInvalid(o.Where(std::string(table) + "." + path), what.substr(colon + 2));
  }
  ThrowInvalid(o.Where(fallback_key), what);
}

std::string Quoted(std::string_view s) { return internal::Quoted(s); }

mb::WordOrder WordOrderOf(const Origins& o, const std::string& key, const std::string& value) {
  const auto order = mb::ParseWordOrder(value);
  if (!order) {
    ThrowInvalid(o.Where(key),
                 "must be \"ABCD\", \"CDAB\", \"BADC\" or \"DCBA\", got " + Quoted(value));
  }
  return *order;
}

bool Has(const mb::PollerConfig& p, std::string_view name) {
  for (const mb::BlockConfig& b : p.blocks) {
    for (const mb::FieldConfig& f : b.fields) {
      if (f.name == name) return true;
    }
  }
  return false;
}

}  // namespace

mb::PollerConfig ModbusPollerConfigOf(const DaemonConfig& c) {
  const Origins& o = c.origins;
  mb::PollerConfig p;
  if (c.cell_link_kind == "modbus-tcp") {
    p.transport = mb::Transport::kTcp;
  } else if (c.cell_link_kind == "modbus-rtu") {
    p.transport = mb::Transport::kRtu;
  } else {
    ThrowInvalid(
        o.Where("cell_link.kind"),
        Quoted(c.cell_link_kind) + " is not a Modbus kind (\"modbus-tcp\", \"modbus-rtu\")");
  }
  p.host = c.cell_link_host;
  p.port = c.cell_link_port;
  p.device = c.cell_link_device;
  p.baud = c.cell_link_baud;
  if (c.cell_link_parity != "N" && c.cell_link_parity != "E" && c.cell_link_parity != "O") {
    ThrowInvalid(
        o.Where("cell_link.parity"),
        "must be \"N\", \"E\" or \"O\" (none, even, odd), got " + Quoted(c.cell_link_parity));
  }
  p.parity = c.cell_link_parity[0];
  p.data_bits = c.cell_link_data_bits;
  p.stop_bits = c.cell_link_stop_bits;
  p.rs485 = c.cell_link_rs485;
  p.unit_id = c.cell_link_unit_id;
  p.rate_hz = c.cell_link_rate_hz;
  p.response_timeout = milliseconds(c.cell_link_response_timeout_ms);
  p.byte_timeout = milliseconds(c.cell_link_byte_timeout_ms);
  p.reconnect_min = milliseconds(c.cell_link_reconnect_min_ms);
  p.reconnect_max = milliseconds(c.cell_link_reconnect_max_ms);
  p.stale_periods = c.cell_link_stale_periods;
  p.realtime_priority = c.cell_link_realtime_priority;
  if (c.cell_link_pose_frame == "tool") {
    p.pose_frame = drivers::PoseFrame::kTool;
  } else if (c.cell_link_pose_frame == "flange") {
    p.pose_frame = drivers::PoseFrame::kFlange;
  } else {
    ThrowInvalid(o.Where("cell_link.pose_frame"),
                 "must be \"tool\" or \"flange\", got " + Quoted(c.cell_link_pose_frame));
  }
  for (std::size_t i = 0; i < c.cell_link_blocks.size(); ++i) {
    const ModbusBlock& b = c.cell_link_blocks[i];
    const std::string at = "cell_link.blocks[" + std::to_string(i) + "]";
    mb::BlockConfig block;
    block.start_address = b.start_address;
    block.count = b.count;
    const auto function = mb::ParseRegisterFunction(b.function);
    if (!function) {
      ThrowInvalid(o.Where(at + ".function"),
                   "must be \"holding\" (FC3) or \"input\" (FC4), got " + Quoted(b.function));
    }
    block.function = *function;
    for (std::size_t j = 0; j < b.fields.size(); ++j) {
      const ModbusField& f = b.fields[j];
      const std::string fat = at + ".fields[" + std::to_string(j) + "]";
      mb::FieldConfig field;
      field.name = f.name;
      field.offset = f.offset;
      const auto type = mb::ParseValueType(f.type);
      if (!type) {
        ThrowInvalid(o.Where(fat + ".type"),
                     "must be \"int16\", \"uint16\", \"int32\", \"uint32\" or \"float32\", got " +
                         Quoted(f.type));
      }
      field.type = *type;
      field.word_order = WordOrderOf(o, fat + ".word_order", f.word_order);
      field.scale = f.scale;
      field.unit = f.unit;
      block.fields.push_back(std::move(field));
    }
    p.blocks.push_back(std::move(block));
  }
  try {
    p.Validate();
  } catch (const drivers::BusError& e) {
    ThrowAsConfigError(e, o, "modbus", "cell_link", kPollerKeys, "cell_link.kind");
  }
  if (!Has(p, "x") && !Has(p, "fz")) {
    ThrowInvalid(o.Where("cell_link.blocks"),
                 "the map has neither a pose (fields x, y, z, qw, qx, qy, qz) nor a force (field "
                 "fz): live mode would get nothing from it");
  }
  return p;
}

mb::HandshakeServerConfig ModbusServerConfigOf(const DaemonConfig& c) {
  const Origins& o = c.origins;
  mb::HandshakeServerConfig s;
  s.bind_address = c.modbus_server_bind_address;
  s.port = c.modbus_server_port;
  s.max_clients = c.modbus_server_max_clients;
  s.word_order = WordOrderOf(o, "modbus_server.word_order", c.modbus_server_word_order);
  s.heartbeat_period = milliseconds(c.modbus_server_heartbeat_period_ms);
  s.plc_heartbeat_period = milliseconds(c.modbus_server_plc_heartbeat_period_ms);
  s.plc_stale_periods = c.modbus_server_plc_stale_periods;
  s.frame_timeout = milliseconds(c.modbus_server_frame_timeout_ms);
  s.idle_timeout = milliseconds(c.modbus_server_idle_timeout_ms);
  try {
    s.Validate();
  } catch (const drivers::BusError& e) {
    ThrowAsConfigError(e, o, "modbus_server", "modbus_server", kServerKeys,
                       "modbus_server.enabled");
  }
  return s;
}

}  // namespace surfgrind::config
