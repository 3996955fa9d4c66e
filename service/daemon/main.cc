// `surfgrindd`: the surfgrind daemon. Reads its configuration (a TOML file, overridden by
// flags), opens the store, serves the gRPC API and /metrics, and handles SIGTERM/SIGINT (a
// graceful shutdown) and SIGHUP (reload what can be reloaded). Under systemd it reports
// READY, RELOADING and STOPPING through sd_notify (Type=notify). With a [cell_link] it opens
// the bus the cell reports poses and forces on (CAN or Modbus, by kind; daemon/cell_link.h), and
// live mode follows released programs.
#include <signal.h>
#include <spdlog/sinks/basic_file_sink.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/spdlog.h>
#include <systemd/sd-daemon.h>

#include <CLI/CLI.hpp>
#include <fstream>
#include <iostream>
#include <sstream>

#include "daemon/cell_link.h"
#include "daemon/log_context.h"
#include "daemon/server.h"
#include "surfgrind/config/config.h"
#include "surfgrind/config/modbus.h"
#include "surfgrind/metrics/server.h"
#include "surfgrind/service/exit_codes.h"
#include "surfgrind/sim/error.h"

namespace {

using namespace surfgrind;

std::string ReadFile(const std::filesystem::path& path, const std::string& key) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error(ErrorCode::kNotFound, key, "cannot read '" + path.string() + "'");
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

std::vector<daemon::Token> TokensOf(const config::DaemonConfig& c) {
  std::vector<daemon::Token> out;
  auto add = [&](const config::TokenEntry& t) {
    daemon::Token d;
    d.name = t.name;
    d.token = t.token;
    d.role = t.role == config::Role::kOperator     ? daemon::Role::kOperator
             : t.role == config::Role::kController ? daemon::Role::kController
                                                   : daemon::Role::kViewer;
    out.push_back(d);
  };
  for (const auto& t : c.tokens) add(t);
  for (const auto& t : c.file_tokens) add(t);
  return out;
}

store::StoreOptions RetentionOf(const config::DaemonConfig& c) {
  store::StoreOptions o;
  o.max_finished_jobs = c.max_finished_jobs;
  o.max_age_ms = static_cast<int64_t>(c.max_age_days) * 24 * 3600 * 1000;
  return o;
}

daemon::ServerSettings SettingsOf(const config::DaemonConfig& c) {
  daemon::ServerSettings s;
  s.listen = c.listen;
  s.max_message_mib = c.max_message_mib;
  s.max_upload_mib = c.max_upload_mib;
  s.reflection = c.reflection;
  if (!c.tls_cert_file.empty()) {
    s.tls_cert_pem = ReadFile(c.tls_cert_file, "tls.cert_file");
    s.tls_key_pem = ReadFile(c.tls_key_file, "tls.key_file");
  }
  if (!c.tls_client_ca_file.empty()) {
    s.tls_client_ca_pem = ReadFile(c.tls_client_ca_file, "tls.client_ca_file");
  }
  s.tokens = TokensOf(c);
  s.shutdown_grace_s = c.shutdown_grace_s;
  s.store_dir = c.store_dir;
  s.retention = RetentionOf(c);
  s.jobs.workers = config::EffectiveWorkers(c);
  s.jobs.queue_capacity = c.queue_capacity;
  s.jobs.max_attempts = c.max_attempts;
  s.jobs.max_program_points = c.max_program_points;
  s.link.kind = c.release_link;
  s.link.directory = c.release_dir;
  if (c.modbus_server_enabled) s.plc = config::ModbusServerConfigOf(c);  // validated: no throw
  return s;
}

Eigen::Isometry3d IsometryOf(const config::DaemonConfig::Transform& x) {
  Eigen::Isometry3d X = Eigen::Isometry3d::Identity();
  X.translation() = Eigen::Vector3d(x[0], x[1], x[2]);
  X.linear() = Eigen::Quaterniond(x[3], x[4], x[5], x[6]).normalized().toRotationMatrix();
  return X;
}

live::CellCalibration CalibrationOf(const config::DaemonConfig& c) {
  live::CellCalibration cal;
  cal.mount = c.calibration_mount == "wheel_on_robot" ? live::Mount::kWheelOnRobot
                                                      : live::Mount::kPartOnRobot;
  cal.X_TW = IsometryOf(c.calibration_x_tw);
  cal.X_BC = IsometryOf(c.calibration_x_bc);
  cal.X_BW = IsometryOf(c.calibration_x_bw);
  cal.X_TC = IsometryOf(c.calibration_x_tc);
  return cal;
}

void SetupLogging(const config::DaemonConfig& c) {
  std::shared_ptr<spdlog::logger> logger;
  if (c.log_file.empty()) {
    logger = std::make_shared<spdlog::logger>("surfgrindd",
                                              std::make_shared<spdlog::sinks::stderr_sink_mt>());
  } else {
    logger = std::make_shared<spdlog::logger>(
        "surfgrindd", std::make_shared<spdlog::sinks::basic_file_sink_mt>(c.log_file.string()));
  }
  logger->set_formatter(daemon::MakeLogFormatter(c.log_format));
  logger->set_level(spdlog::level::from_str(c.log_level));
  logger->flush_on(spdlog::level::info);
  spdlog::set_default_logger(logger);
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"surfgrindd: the surfgrind daemon (gRPC API, job store, release gate)"};
  config::Flags flags;
  config::AddFlags(app, flags);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int code = app.exit(e);
    return code == 0 ? service::kExitOk : service::kExitUsage;
  }
  // The signals are taken by one thread with sigwait; block them before any thread starts.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  config::DaemonConfig cfg;
  try {
    cfg = config::Resolve(flags);
    if (flags.check_config) {
      for (const std::string& w : config::Warnings(cfg)) std::cerr << "warning: " << w << "\n";
      std::cout << "configuration OK\n";
      return service::kExitOk;
    }
    if (flags.print_config) {
      std::cout << config::ToToml(cfg);
      return service::kExitOk;
    }
  } catch (const Error& e) {
    std::cerr << "surfgrindd: configuration error: " << e.what() << "\n";
    return service::kExitInvalidInput;
  }

  SetupLogging(cfg);
  for (const std::string& w : config::Warnings(cfg)) spdlog::warn("{}", w);
  metrics::Registry registry;
  std::unique_ptr<daemon::CellLinkRunner> cell_link;  // outlives the daemon, which reads it
  std::unique_ptr<daemon::Daemon> d;
  std::unique_ptr<metrics::MetricsServer> metrics_server;
  try {
    daemon::ServerSettings settings = SettingsOf(cfg);
    if (!cfg.cell_link_kind.empty()) {
      cell_link = daemon::CellLinkRunner::Open(cfg);  // throws Error naming cell_link.kind
      settings.poses = cell_link->poses();
      settings.forces = cell_link->forces();
      settings.cell_link_health = [link = cell_link.get()] { return link->health(); };
    }
    settings.calibration = CalibrationOf(cfg);
    d = std::make_unique<daemon::Daemon>(std::move(settings), nullptr, &registry);
    d->Start();
    if (!cfg.metrics_listen.empty()) {
      metrics_server = std::make_unique<metrics::MetricsServer>(registry, cfg.metrics_listen);
      metrics_server->Start();
      spdlog::info("metrics on http://{}/metrics (port {})", cfg.metrics_listen,
                   metrics_server->port());
    }
  } catch (const Error& e) {
    spdlog::critical("cannot start: {}", e.what());
    if (d) d->Shutdown();
    return service::ExitCodeFor(e.code());
  } catch (const std::exception& e) {
    spdlog::critical("cannot start: {}", e.what());
    if (d) d->Shutdown();
    return service::kExitInternal;
  }
  // The port line is for scripts and tests that start the daemon on port 0.
  std::cout << "surfgrindd: listening on port " << d->port();
  if (metrics_server) std::cout << ", metrics on port " << metrics_server->port();
  if (cell_link && cell_link->port() != 0) std::cout << ", cell link on port " << cell_link->port();
  if (d->plc_port() != 0) std::cout << ", PLC Modbus on port " << d->plc_port();
  std::cout << std::endl;
  sd_notifyf(0, "READY=1\nSTATUS=serving on port %d\nMAINPID=%lu", d->port(),
             static_cast<unsigned long>(getpid()));

  for (;;) {
    int sig = 0;
    if (sigwait(&signals, &sig) != 0) continue;
    if (sig == SIGHUP) {
      sd_notify(0, "RELOADING=1");
      try {
        if (flags.config_file.empty()) {
          spdlog::warn("SIGHUP: started without --config; nothing to reload");
        } else {
          const config::DaemonConfig next = config::Resolve(flags);
          const config::ReloadPlan plan = config::ReloadableDiff(cfg, next);
          for (const auto& key : plan.need_restart) {
            spdlog::warn("SIGHUP: '{}' changed; it takes effect after a restart", key);
          }
          cfg = config::ApplyReload(cfg, next);
          spdlog::set_level(spdlog::level::from_str(cfg.log_level));
          spdlog::default_logger()->set_formatter(daemon::MakeLogFormatter(cfg.log_format));
          d->Reload(TokensOf(cfg), RetentionOf(cfg), cfg.queue_capacity);
          for (const auto& key : plan.applied) spdlog::info("SIGHUP: applied '{}'", key);
        }
      } catch (const Error& e) {
        spdlog::error("SIGHUP: the new configuration is invalid, keeping the old one: {}",
                      e.what());
      }
      sd_notify(0, "READY=1");
      continue;
    }
    spdlog::info("{} received", sig == SIGTERM ? "SIGTERM" : "SIGINT");
    break;
  }
  sd_notify(0, "STOPPING=1");
  d->Shutdown();
  if (metrics_server) metrics_server->Stop();
  d.reset();  // before the cell link it reads
  cell_link.reset();
  return service::kExitOk;
}
