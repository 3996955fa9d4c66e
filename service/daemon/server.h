// surfgrindd's gRPC server: the API of proto/surfgrind/v1/service.proto over the job manager,
// the store and the controller link, with bearer-token roles, health, reflection, metrics and a
// graceful shutdown. main.cc only reads the configuration and signals; tests run this in
// process on 127.0.0.1 port 0.
#pragma once

#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "daemon/job_manager.h"
#include "live/live_simulation.h"
#include "surfgrind/drivers/controller_link.h"
#include "surfgrind/drivers/modbus/handshake_server.h"
#include "surfgrind/drivers/sources.h"
#include "surfgrind/metrics/registry.h"
#include "surfgrind/store/store.h"

namespace surfgrind::daemon {

enum class Role { kViewer = 0, kOperator = 1, kController = 2 };

struct Token {
  std::string name;
  std::string token;
  Role role = Role::kViewer;
};

// The cell link's state (the bus the cell reports poses and forces on), for health, /metrics
// and GetLinkStatus. Whoever owns the link provides it (main.cc's cell link runner).
struct CellLinkHealth {
  std::string kind;  // its config name: "cannelloni", "socketcan", "modbus-tcp", ...
  drivers::LinkState state = drivers::LinkState::kUnconfigured;
  std::string detail;  // why it is not monitoring or armed; empty otherwise
  // Event counts since the link started, each only growing, by event name ("frames",
  // "bad_counter", "bad_checksum", "polls", "poll_errors", "missed_cycles", "reconnects", ...):
  // /metrics shows them as surfgrind_cell_link_events_total{link, event}.
  std::vector<std::pair<std::string, std::uint64_t>> counters;
};

struct ServerSettings {
  std::string listen = "127.0.0.1:0";  // host:port; port 0 picks a free one (see port())
  int max_message_mib = 64;            // receive and send limit per message
  int max_upload_mib = 512;            // a whole CreateWorkpiece stream
  bool reflection = true;
  // TLS: PEM contents. A client CA makes it mTLS (client certificates required and verified).
  std::string tls_cert_pem, tls_key_pem, tls_client_ca_pem;
  // Bearer tokens. None configured: every caller has every role (loopback development mode).
  std::vector<Token> tokens;
  int shutdown_grace_s = 10;
  std::filesystem::path store_dir;
  store::StoreOptions retention;
  JobManagerOptions jobs;
  drivers::LinkConfig link;  // used when no link is given to the Daemon
  // Live mode: the cell link's sources (not owned; null: live mode is unavailable), how the
  // measured tool pose maps to the contact frame, and the alert bands.
  drivers::PoseSource* poses = nullptr;
  drivers::ForceSource* forces = nullptr;
  live::CellCalibration calibration;
  live::LiveBands live_bands;
  // The cell link's state for health and /metrics; null: no cell link.
  std::function<CellLinkHealth()> cell_link_health;
  // The Modbus TCP handshake server for the cell PLC ([modbus_server]; docs/PROTOCOLS.md,
  // "# Modbus"); unset: none.
  std::optional<drivers::modbus::HandshakeServerConfig> plc;
};

class Daemon {
 public:
  // `link`: the controller link to release through; null makes one from settings.link.
  explicit Daemon(ServerSettings settings, std::unique_ptr<drivers::ControllerLink> link = nullptr,
                  metrics::Registry* registry = nullptr);
  ~Daemon();

  // Opens the store, re-queues interrupted jobs, starts the workers and the server. Throws
  // surfgrind::Error (naming the store folder or the listen address) when it cannot.
  void Start();
  int port() const;      // the bound port
  int plc_port() const;  // the PLC handshake server's port; 0 without one
  // Health NOT_SERVING, submissions refused (UNAVAILABLE), running jobs stopped at a contact
  // point and re-queued, watch streams finished, then the server stops (forcing what is left
  // after the grace). Idempotent; safe from any thread but a gRPC callback.
  void Shutdown();
  // Blocks until Shutdown has finished.
  void Wait();

  // SIGHUP: tokens, retention and the queue bound apply at once.
  void Reload(const std::vector<Token>& tokens, const store::StoreOptions& retention,
              int queue_capacity);

  JobManager& jobs();
  store::Store& store();
  drivers::ControllerLink& link();
  metrics::Registry& registry();

  struct Impl;  // the services and their state (server.cc)

 private:
  std::unique_ptr<Impl> impl_;
};

// The gRPC status for an error of ours: the code one to one, the message "field: reason".
// (Declared here so the tests can check the mapping on its own.)
int GrpcCodeFor(ErrorCode code);

}  // namespace surfgrind::daemon
