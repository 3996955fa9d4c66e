// SIGHUP: which changed keys the running daemon takes over and which wait for a restart.
#include "surfgrind/config/config.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::config {
namespace {

struct KeyRule {
  const char* key;
  bool live;  // applied on SIGHUP; otherwise the running value stays until a restart
  bool (*differs)(const DaemonConfig&, const DaemonConfig&);
  void (*copy)(DaemonConfig& to, const DaemonConfig& from);
};

template <auto kMember>
KeyRule Member(const char* key, bool live) {
  return {key, live,
          [](const DaemonConfig& a, const DaemonConfig& b) { return a.*kMember != b.*kMember; },
          [](DaemonConfig& to, const DaemonConfig& from) { to.*kMember = from.*kMember; }};
}

// Every key of DaemonConfig, once. Live are the values surfgrindd's SIGHUP handler hands to the
// running daemon (tokens, retention, queue capacity, log level and format); the others are baked
// into the gRPC server, the worker pool, the job manager, the log sink, the open store or the
// release link when those are built. A key moves to live only together with the handler.
const std::vector<KeyRule>& Rules() {
  static const std::vector<KeyRule> rules = {
      Member<&DaemonConfig::listen>("server.listen", false),
      Member<&DaemonConfig::allow_insecure_remote>("server.allow_insecure_remote", false),
      Member<&DaemonConfig::max_message_mib>("server.max_message_mib", false),
      Member<&DaemonConfig::reflection>("server.reflection", false),
      Member<&DaemonConfig::shutdown_grace_s>("server.shutdown_grace_s", false),
      Member<&DaemonConfig::tls_cert_file>("tls.cert_file", false),
      Member<&DaemonConfig::tls_key_file>("tls.key_file", false),
      Member<&DaemonConfig::tls_client_ca_file>("tls.client_ca_file", false),
      Member<&DaemonConfig::tokens>("auth.tokens", true),
      // The path and what was read from it travel together.
      {"auth.tokens_file", true,
       [](const DaemonConfig& a, const DaemonConfig& b) {
         return a.tokens_file != b.tokens_file || a.file_tokens != b.file_tokens;
       },
       [](DaemonConfig& to, const DaemonConfig& from) {
         to.tokens_file = from.tokens_file;
         to.file_tokens = from.file_tokens;
       }},
      Member<&DaemonConfig::workers>("workers.threads", false),
      Member<&DaemonConfig::queue_capacity>("workers.queue_capacity", true),
      Member<&DaemonConfig::max_attempts>("workers.max_attempts", false),
      Member<&DaemonConfig::store_dir>("store.directory", false),
      Member<&DaemonConfig::max_finished_jobs>("store.max_finished_jobs", true),
      Member<&DaemonConfig::max_age_days>("store.max_age_days", true),
      Member<&DaemonConfig::log_format>("log.format", true),
      Member<&DaemonConfig::log_level>("log.level", true),
      Member<&DaemonConfig::log_file>("log.file", false),
      Member<&DaemonConfig::metrics_listen>("metrics.listen", false),
      Member<&DaemonConfig::release_link>("release.link", false),
      Member<&DaemonConfig::release_dir>("release.directory", false),
      Member<&DaemonConfig::max_program_points>("limits.max_program_points", false),
      Member<&DaemonConfig::max_upload_mib>("limits.max_upload_mib", false),
      // The cell link's bus and the calibration are built into live mode at start.
      Member<&DaemonConfig::cell_link_kind>("cell_link.kind", false),
      Member<&DaemonConfig::cell_link_local_address>("cell_link.local_address", false),
      Member<&DaemonConfig::cell_link_local_port>("cell_link.local_port", false),
      Member<&DaemonConfig::cell_link_remote_address>("cell_link.remote_address", false),
      Member<&DaemonConfig::cell_link_remote_port>("cell_link.remote_port", false),
      Member<&DaemonConfig::cell_link_channel>("cell_link.channel", false),
      Member<&DaemonConfig::cell_link_base_id>("cell_link.base_id", false),
      Member<&DaemonConfig::cell_link_extended_ids>("cell_link.extended_ids", false),
      Member<&DaemonConfig::cell_link_max_counter_step>("cell_link.max_counter_step", false),
      Member<&DaemonConfig::cell_link_file>("cell_link.file", false),
      Member<&DaemonConfig::cell_link_host>("cell_link.host", false),
      Member<&DaemonConfig::cell_link_port>("cell_link.port", false),
      Member<&DaemonConfig::cell_link_device>("cell_link.device", false),
      Member<&DaemonConfig::cell_link_baud>("cell_link.baud", false),
      Member<&DaemonConfig::cell_link_parity>("cell_link.parity", false),
      Member<&DaemonConfig::cell_link_data_bits>("cell_link.data_bits", false),
      Member<&DaemonConfig::cell_link_stop_bits>("cell_link.stop_bits", false),
      Member<&DaemonConfig::cell_link_rs485>("cell_link.rs485", false),
      Member<&DaemonConfig::cell_link_unit_id>("cell_link.unit_id", false),
      Member<&DaemonConfig::cell_link_rate_hz>("cell_link.rate_hz", false),
      Member<&DaemonConfig::cell_link_response_timeout_ms>("cell_link.response_timeout_ms", false),
      Member<&DaemonConfig::cell_link_byte_timeout_ms>("cell_link.byte_timeout_ms", false),
      Member<&DaemonConfig::cell_link_reconnect_min_ms>("cell_link.reconnect_min_ms", false),
      Member<&DaemonConfig::cell_link_reconnect_max_ms>("cell_link.reconnect_max_ms", false),
      Member<&DaemonConfig::cell_link_stale_periods>("cell_link.stale_periods", false),
      Member<&DaemonConfig::cell_link_realtime_priority>("cell_link.realtime_priority", false),
      Member<&DaemonConfig::cell_link_pose_frame>("cell_link.pose_frame", false),
      Member<&DaemonConfig::cell_link_blocks>("cell_link.blocks", false),
      // The PLC's handshake server is opened at start.
      Member<&DaemonConfig::modbus_server_enabled>("modbus_server.enabled", false),
      Member<&DaemonConfig::modbus_server_bind_address>("modbus_server.bind_address", false),
      Member<&DaemonConfig::modbus_server_port>("modbus_server.port", false),
      Member<&DaemonConfig::modbus_server_max_clients>("modbus_server.max_clients", false),
      Member<&DaemonConfig::modbus_server_word_order>("modbus_server.word_order", false),
      Member<&DaemonConfig::modbus_server_heartbeat_period_ms>("modbus_server.heartbeat_period_ms",
                                                               false),
      Member<&DaemonConfig::modbus_server_plc_heartbeat_period_ms>(
          "modbus_server.plc_heartbeat_period_ms", false),
      Member<&DaemonConfig::modbus_server_plc_stale_periods>("modbus_server.plc_stale_periods",
                                                             false),
      Member<&DaemonConfig::modbus_server_frame_timeout_ms>("modbus_server.frame_timeout_ms",
                                                            false),
      Member<&DaemonConfig::modbus_server_idle_timeout_ms>("modbus_server.idle_timeout_ms", false),
      Member<&DaemonConfig::calibration_mount>("calibration.mount", false),
      Member<&DaemonConfig::calibration_x_tw>("calibration.x_tw", false),
      Member<&DaemonConfig::calibration_x_bc>("calibration.x_bc", false),
      Member<&DaemonConfig::calibration_x_bw>("calibration.x_bw", false),
      Member<&DaemonConfig::calibration_x_tc>("calibration.x_tc", false),
  };
  return rules;
}

}  // namespace

ReloadPlan ReloadableDiff(const DaemonConfig& old_config, const DaemonConfig& new_config) {
  ReloadPlan plan;
  for (const KeyRule& r : Rules()) {
    if (!r.differs(old_config, new_config)) continue;
    (r.live ? plan.applied : plan.need_restart).emplace_back(r.key);
  }
  return plan;
}

DaemonConfig ApplyReload(const DaemonConfig& old_config, const DaemonConfig& new_config) {
  DaemonConfig effective = new_config;
  std::string kept;
  for (const KeyRule& r : Rules()) {
    if (r.live || !r.differs(old_config, new_config)) continue;
    r.copy(effective, old_config);
    kept += (kept.empty() ? "" : ", ") + std::string(r.key);
    // The running value's origin, so that an error names what is actually running.
    if (const auto it = old_config.origins.by_key.find(r.key);
        it != old_config.origins.by_key.end()) {
      effective.origins.by_key[r.key] = it->second;
    } else {
      effective.origins.by_key.erase(r.key);
    }
  }
  try {
    Validate(effective);
  } catch (const Error& e) {
    if (kept.empty()) throw;
    throw Error(e.code(), e.where(),
                e.reason() + " (after the reload, with " + kept +
                    " still at the running value until a restart; the reload is refused, restart "
                    "to apply the new configuration as a whole)");
  }
  return effective;
}

}  // namespace surfgrind::config
