// The daemon's configuration: one TOML file (deploy/surfgrindd.toml explains every key), overridden
// by command-line flags, validated once at start and again on every SIGHUP. Every mistake is a
// surfgrind::Error naming the file and key (or the flag) and the reason; nothing is clamped or
// ignored silently.
#pragma once

#include <array>
#include <cstdint>
#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace CLI {
class App;
}

namespace surfgrind::config {

// ----------------------------------------------------------------------------------------------
// Roles. A bearer token maps to exactly one role:
//   viewer     — query jobs, results and the store (read only).
//   operator   — viewer + submit and cancel jobs.
//   controller — viewer + release an accepted program to the robot controller.
// Operator and controller are deliberately disjoint beyond viewing: whoever writes a program cannot
// also send it to the robot with the same credential (four eyes); a person who needs both holds
// two tokens.
enum class Role { kViewer, kOperator, kController };
enum class Action { kQuery, kSubmit, kCancel, kRelease };

const char* RoleName(Role role);        // "viewer", "operator", "controller"
const char* ActionName(Action action);  // "query", "submit", "cancel", "release"
std::optional<Role> ParseRole(std::string_view name);
bool RoleAllows(Role role, Action action);

struct TokenEntry {
  std::string name;   // who holds it, for logs and audit ([A-Za-z0-9._@-], 1..64 characters)
  std::string token;  // the secret: 16..512 printable ASCII characters, no spaces
  Role role = Role::kViewer;
  bool operator==(const TokenEntry&) const = default;
};

// Where each key's value came from ("surfgrindd.toml: server.listen" or "--listen"), so that an
// error found after flags were applied names what the user actually wrote. It is bookkeeping, not
// configuration: two configs that differ only in origins are equal.
struct Origins {
  std::string file;                           // the config file's name as given; empty: none
  std::map<std::string, std::string> by_key;  // key path -> flag that set it ("--listen")
  // "--listen" when a flag set the key, else "<file>: <key>" (or just "<key>" without a file).
  std::string Where(const std::string& key) const;
  bool operator==(const Origins&) const { return true; }
};

// One value of a Modbus register map ([[cell_link.blocks.fields]]); the strings are the names
// drivers::modbus parses (register_map.h, codec.h).
struct ModbusField {
  // name: [a-z0-9_]+, unique over the map; x y z qw qx qy qz make a pose, fz (with fx, fy) a force
  std::string name;
  int offset = 0;                   // offset: registers from the block's start
  std::string type = "float32";     // type: "int16", "uint16", "int32", "uint32" or "float32"
  std::string word_order = "ABCD";  // word_order: "ABCD", "CDAB", "BADC" or "DCBA"
  double scale = 1.0;               // scale: value = raw * scale; finite, non-zero
  std::string unit;                 // unit: "mm" for x, y, z and "N" for the forces
  bool operator==(const ModbusField&) const = default;
};

// One block of registers read in one request ([[cell_link.blocks]]).
struct ModbusBlock {
  int start_address = 0;             // start_address: 0-based, 0..65535
  int count = 0;                     // count: registers, 1..125
  std::string function = "holding";  // function: "holding" (FC3) or "input" (FC4)
  std::vector<ModbusField> fields;   // [[cell_link.blocks.fields]]
  bool operator==(const ModbusBlock&) const = default;
};

// The effective configuration. Keys are named [table] key, as in the file.
struct DaemonConfig {
  // [server] the gRPC API.
  std::string listen = "127.0.0.1:50051";  // listen: host:port, [v6]:port or unix:/path; port 0
                                           // picks a free port (the daemon logs the one it got)
  bool allow_insecure_remote = false;      // allow_insecure_remote: listen beyond loopback without
                                           // TLS and tokens (never in production)
  int max_message_mib = 64;   // max_message_mib: gRPC receive limit per message (gRPC's 4 MiB
                              // default is smaller than a dense program or a STEP upload)
  bool reflection = true;     // reflection: gRPC server reflection, so grpcurl works without protos
  int shutdown_grace_s = 10;  // shutdown_grace_s: on SIGTERM, how long running calls may finish
                              // (1..3600)

  // [tls] PEM files. cert_file + key_file: TLS; client_ca_file as well: mTLS (clients must present
  // a certificate signed by that CA). Empty: off.
  std::filesystem::path tls_cert_file;
  std::filesystem::path tls_key_file;
  std::filesystem::path tls_client_ca_file;

  // [auth] Bearer tokens ("authorization: Bearer <token>"). With at least one token configured
  // (inline or in tokens_file) every call needs a valid one. With none, on a loopback listener,
  // every caller has every role: the loopback development mode. Beyond loopback tokens are
  // mandatory (unless allow_insecure_remote).
  std::vector<TokenEntry> tokens;       // [[auth.tokens]] name, role, token
  std::filesystem::path tokens_file;    // auth.tokens_file: a TOML file of [[tokens]] entries with
                                        // the same keys (keep secrets out of the main config;
                                        // mode 0640 root:surfgrind or 0600)
  std::vector<TokenEntry> file_tokens;  // read from tokens_file by ParseConfig (never printed)

  // [workers]
  int workers = 0;          // threads: simulation worker threads; 0 = one per core
  int queue_capacity = 64;  // queue_capacity: jobs waiting for a worker; beyond it, submissions
                            // are refused with RESOURCE_EXHAUSTED
  int max_attempts = 5;     // max_attempts: a job the daemon died during this many times is
                            // FAILED at the next start, not run again

  // [store] the SQLite job store and its retention.
  std::filesystem::path store_dir = "/var/lib/surfgrind";  // directory
  int64_t max_finished_jobs = 10000;  // max_finished_jobs: oldest finished jobs beyond it are
                                      // deleted; 0 = no count limit
  int max_age_days = 90;              // max_age_days: finished jobs older are deleted; 0 = no limit

  // [log] spdlog.
  std::string log_format = "text";  // format: "text" or "json" (one object per line)
  std::string log_level = "info";   // level: trace, debug, info, warn, error, critical, off
  std::filesystem::path log_file;   // file: empty = stderr (the journal under systemd)

  // [metrics] Prometheus text exposition at http://<listen>/metrics (no auth, plain HTTP).
  std::string metrics_listen = "127.0.0.1:9464";  // listen: host:port; empty = off

  // [release] how an accepted program reaches the robot controller.
  std::string release_link = "loopback";  // link: "loopback" (recorded only, nothing leaves the
                                          // daemon) or "directory" (written into directory)
  std::filesystem::path release_dir;      // directory: required by link = "directory"

  // [limits] refuse oversized jobs before simulating them.
  int max_program_points = 1'000'000;  // max_program_points: points over all paths of a program
  int max_upload_mib = 512;            // max_upload_mib: all files uploaded with one job, together

  // [cell_link] the bus the cell sends measured poses, forces (and, over CAN, its heartbeat) on;
  // live mode reads it, health and /metrics show its state. The kind names the implementation
  // (docs/PROTOCOLS.md "# CAN" and "# Modbus"); every key another kind uses must keep its
  // default. All keys need a restart.
  std::string cell_link_kind;  // kind: "" (none: live mode unavailable), "cannelloni",
                               // "socketcan", "loopback" (in-process, for tests), "replay" (a
                               // candump -L log), "modbus-tcp" or "modbus-rtu"
  std::string cell_link_local_address = "0.0.0.0";  // local_address: cannelloni, where this end
                                                    // listens (numeric IPv4)
  int cell_link_local_port = 0;  // local_port: cannelloni, 0..65535; 0 = any free port (logged)
  std::string cell_link_remote_address;  // remote_address: cannelloni, the peer (numeric IPv4);
                                         // datagrams from anyone else are dropped
  int cell_link_remote_port = 0;         // remote_port: cannelloni, the peer's port (1..65535)
  std::string cell_link_channel;  // channel: socketcan, the interface ("can0"); loopback, the bus
  int64_t cell_link_base_id = 0x120;    // base_id: the CAN kinds, the first id of the block of 8 (a
                                        // multiple of 8, base_id + 7 <= 0x7FF, or <= 0x1FFFFFFF
                                        // with extended_ids); 0x120 as FrameLayout's
  bool cell_link_extended_ids = false;  // extended_ids: the CAN kinds, the block's ids are 29-bit
  int cell_link_max_counter_step = 15;  // max_counter_step: the CAN kinds, the largest rolling-
                                        // counter step taken as lost messages, not a broken
                                        // stream (1..127; FrameLayout's)
  std::filesystem::path cell_link_file;  // file: replay, the candump -L log, played once in its
                                         // recorded timing

  // The Modbus kinds poll a register map (drivers::modbus::PollerConfig; the defaults are its).
  std::string cell_link_host = "127.0.0.1";  // host: modbus-tcp, the device's IPv4 address
  int cell_link_port = 502;                  // port: modbus-tcp, 1..65535
  std::string cell_link_device;              // device: modbus-rtu, the serial line ("/dev/ttyUSB0")
  int cell_link_baud = 115200;               // baud: modbus-rtu
  std::string cell_link_parity = "N";        // parity: modbus-rtu, "N", "E" or "O"
  int cell_link_data_bits = 8;               // data_bits: modbus-rtu, 5..8
  int cell_link_stop_bits = 1;               // stop_bits: modbus-rtu, 1 or 2
  bool cell_link_rs485 = false;              // rs485: modbus-rtu, switch the line to RS-485 mode
  int cell_link_unit_id = 1;                 // unit_id: 0..255 over TCP, 1..247 over RTU
  double cell_link_rate_hz = 100.0;          // rate_hz: poll cycles per second, (0, 250]
  int cell_link_response_timeout_ms = 50;    // response_timeout_ms: per request (and connect)
  int cell_link_byte_timeout_ms = 20;        // byte_timeout_ms: between bytes of a response
  int cell_link_reconnect_min_ms = 50;       // reconnect_min_ms: the first retry's wait, doubled
  int cell_link_reconnect_max_ms = 2000;     // reconnect_max_ms: ... up to this
  int cell_link_stale_periods = 5;           // stale_periods: fault after this many periods
                                             // without a successful cycle (1..1000)
  int cell_link_realtime_priority = 0;       // realtime_priority: 0 off; 1..99 SCHED_FIFO for the
                                             // Modbus polling thread (needs LimitRTPRIO= or
                                             // CAP_SYS_NICE; refused: a warning, normal priority)
  std::string cell_link_pose_frame = "tool";  // pose_frame: "tool" or "flange", what the pose
                                              // fields (x, y, z, qw, qx, qy, qz) describe
  std::vector<ModbusBlock> cell_link_blocks;  // [[cell_link.blocks]]: the register map

  // [modbus_server] the Modbus TCP handshake server for the cell PLC (docs/PROTOCOLS.md, "The
  // handshake server"; drivers::modbus::HandshakeServerConfig, whose defaults these are). All
  // keys need a restart.
  bool modbus_server_enabled = false;  // enabled: serve the handshake map
  // bind_address: numeric IPv4; beyond loopback only with server.allow_insecure_remote (Modbus
  // has no authentication).
  std::string modbus_server_bind_address = "127.0.0.1";
  int modbus_server_port = 502;       // port: 0..65535 (502 needs CAP_NET_BIND_SERVICE; 0 any)
  int modbus_server_max_clients = 8;  // max_clients: served at once, 1..64
  std::string modbus_server_word_order = "ABCD";    // word_order: of 32-bit values: "ABCD",
                                                    // "CDAB", "BADC" or "DCBA"
  int modbus_server_heartbeat_period_ms = 100;      // heartbeat_period_ms: 10..10000
  int modbus_server_plc_heartbeat_period_ms = 100;  // plc_heartbeat_period_ms: 10..10000
  int modbus_server_plc_stale_periods = 3;          // plc_stale_periods: 1..100
  int modbus_server_frame_timeout_ms = 500;         // frame_timeout_ms: 10..60000
  int modbus_server_idle_timeout_ms = 60000;        // idle_timeout_ms: 0 (never) or 100..86400000

  // [calibration] how the measured tool pose maps to the contact frame (docs/NOTATION.md). A
  // transform is [x, y, z, qw, qx, qy, qz]: the position in mm and a unit quaternion. Identity
  // by default. All keys need a restart.
  using Transform = std::array<double, 7>;
  static constexpr Transform kIdentity = {0, 0, 0, 1, 0, 0, 0};
  std::string calibration_mount = "part_on_robot";  // mount: "part_on_robot" (X_TW, X_BC fixed)
                                                    // or "wheel_on_robot" (X_BW, X_TC fixed)
  Transform calibration_x_tw = kIdentity;  // x_tw: part on robot, the workpiece in the tool frame
  Transform calibration_x_bc = kIdentity;  // x_bc: part on robot, the wheel's contact frame in B
  Transform calibration_x_bw = kIdentity;  // x_bw: wheel on robot, the workpiece in the base B
  Transform calibration_x_tc = kIdentity;  // x_tc: wheel on robot, the contact frame in the tool

  Origins origins;  // not configuration; see Origins

  bool operator==(const DaemonConfig&) const = default;
};

// ----------------------------------------------------------------------------------------------
// Reading and checking.

// Parses TOML text and checks every key on its own: unknown keys (with a did-you-mean for near
// misses), types, ranges, enumerations, listen syntax, tokens. Reads auth.tokens_file (into
// file_tokens). Relative paths resolve against base_dir (left as written when it is empty).
// Errors: Error{kInvalidArgument, "<source_name>: <key path>", reason}, e.g.
// ("surfgrindd.toml: workers.queue_capacity", "must be >= 1, got 0"); a TOML syntax error gives
// where = "<source_name>:<line>:<column>". Rules between keys are Validate's, so that flags can
// still fix them.
DaemonConfig ParseConfig(std::string_view toml_text, const std::string& source_name,
                         const std::filesystem::path& base_dir = {});

// Reads the file (NOT_FOUND when it cannot be read) and parses it with base_dir = its folder.
DaemonConfig LoadConfig(const std::filesystem::path& file);

// Every rule: each key's own (again, for values set by flags or in code) and those between keys:
// tls cert and key both or neither, client CA only with them; listen addresses parse; metrics and
// server listeners do not collide; beyond loopback needs TLS and tokens unless
// allow_insecure_remote; link = "directory" needs an existing release directory and "loopback"
// none; named files (TLS, log file's folder) exist and are readable, TLS files look like PEM;
// cell_link has the keys its kind needs and the others at their defaults, and a Modbus kind's
// register map passes drivers::modbus::PollerConfig::Validate (its errors name the key,
// "cell_link.blocks[0].fields[2].offset"); modbus_server passes HandshakeServerConfig::Validate
// and binds beyond loopback only with allow_insecure_remote; calibration sets only the
// transforms of its mount.
// Errors name the key via config.origins (the flag when one set it).
void Validate(const DaemonConfig& config);

// Things that are allowed but an operator should see in the start-up log: the loopback
// development mode, an insecure remote listener, metrics beyond loopback, secrets readable by
// every user.
std::vector<std::string> Warnings(const DaemonConfig& config);

// The config as TOML, in the order of deploy/surfgrindd.toml; keys set by flags carry a comment
// saying so. Inline token secrets are written as "<redacted>" (which ParseConfig refuses with a
// message saying so) unless redact_tokens is false. ParseConfig(ToToml(c, false)) == c.
std::string ToToml(const DaemonConfig& config, bool redact_tokens = true);

// The worker count in effect: `workers`, or the core count when it is 0 (at least 1).
int EffectiveWorkers(const DaemonConfig& config);

// ----------------------------------------------------------------------------------------------
// Listen addresses.

struct ListenAddress {
  enum class Kind { kTcp, kUnix };
  Kind kind = Kind::kTcp;
  std::string host;   // kTcp: a host name, an IPv4 address or an IPv6 address (no brackets)
  bool ipv6 = false;  // kTcp: host was written [in brackets]
  int port = 0;       // kTcp: 0..65535; 0 = pick a free port
  std::string path;   // kUnix: the socket's path
};

// "host:port", "[v6]:port" or "unix:/path" (also gRPC's "unix:///path"). Throws
// Error{kInvalidArgument, where, reason}.
ListenAddress ParseListenAddress(std::string_view text, const std::string& where);

// True for 127.0.0.0/8, ::1 (and ::ffff:127.x.y.z), "localhost" and unix sockets; false for
// everything else, including a host name that might resolve to loopback and text that does not
// parse.
bool IsLoopback(std::string_view listen_address);

// ----------------------------------------------------------------------------------------------
// Authentication.

// The token whose secret equals bearer_token, among tokens and file_tokens. The comparison takes
// the same time wherever a guess differs and looks at every entry, so timing does not reveal how
// much of a guess was right. Empty: nullopt.
std::optional<TokenEntry> FindToken(const DaemonConfig& config, std::string_view bearer_token);

// True when any token is configured, i.e. calls must carry one.
bool AuthRequired(const DaemonConfig& config);

struct AuthDecision {
  enum class Status { kAllowed, kUnauthenticated, kPermissionDenied };
  Status status = Status::kUnauthenticated;
  std::string caller;  // the token's name; "anonymous" in the loopback development mode
  std::string reason;  // for the gRPC status message; never contains a secret
};
// The decision for one call: allowed when no tokens are configured (development mode), else the
// token must be known (UNAUTHENTICATED otherwise) and its role allow the action
// (PERMISSION_DENIED otherwise). bearer_token is the header value after "Bearer ".
AuthDecision Authorize(const DaemonConfig& config, std::string_view bearer_token, Action action);

// ----------------------------------------------------------------------------------------------
// Command-line flags. A flag overrides the file's key; the file is read first.
struct Flags {
  std::filesystem::path config_file;                 // --config
  std::optional<std::string> listen;                 // --listen           server.listen
  std::optional<std::filesystem::path> store_dir;    // --store            store.directory
  std::optional<int> workers;                        // --workers          workers.threads
  std::optional<int> queue_capacity;                 // --queue-capacity   workers.queue_capacity
  std::optional<std::string> metrics_listen;         // --metrics-listen   metrics.listen ("": off)
  std::optional<std::string> log_format;             // --log-format       log.format
  std::optional<std::string> log_level;              // --log-level        log.level
  std::optional<std::string> release_link;           // --release-link     release.link
  std::optional<std::filesystem::path> release_dir;  // --release-dir      release.directory
  bool allow_insecure_remote = false;                // --allow-insecure-remote (only turns it on)
  bool check_config = false;  // --check-config: validate, print "configuration OK", exit
  bool print_config = false;  // --print-config: print the effective config (redacted), exit
};

// Adds the flags above to `app`; they write into `flags`, which must outlive app's parsing.
void AddFlags(CLI::App& app, Flags& flags);

// The effective config: the file (when --config was given; the built-in defaults otherwise),
// then the flags (paths made absolute against the working directory), then Validate. On SIGHUP
// the daemon calls it again with the same flags, so flags keep overriding the reloaded file.
DaemonConfig Resolve(const Flags& flags);

// ----------------------------------------------------------------------------------------------
// SIGHUP.

// The keys (paths as in the file, e.g. "log.level") whose values differ, split into those the
// daemon applies live and those that keep their old value until a restart:
//   live:    auth.tokens, auth.tokens_file (path or contents), workers.queue_capacity (a
//            smaller queue refuses new jobs until it has drained), store.max_finished_jobs,
//            store.max_age_days, log.format, log.level
//   restart: every server.* key, tls.cert_file, tls.key_file, tls.client_ca_file,
//            workers.threads, store.directory, log.file, metrics.listen, release.link,
//            release.directory, limits.max_program_points, limits.max_upload_mib, every
//            cell_link.*, modbus_server.* and calibration.* key
// (TLS files rewritten in place are not seen either: renewing a certificate needs a restart.)
struct ReloadPlan {
  std::vector<std::string> applied;
  std::vector<std::string> need_restart;
};
ReloadPlan ReloadableDiff(const DaemonConfig& old_config, const DaemonConfig& new_config);

// The config in effect after a reload: new_config's live keys, old_config's restart keys. It is
// validated as a whole, because the mix can break a rule neither side breaks (the old remote
// listener with the new, empty token list): then it throws, and the daemon keeps old_config.
DaemonConfig ApplyReload(const DaemonConfig& old_config, const DaemonConfig& new_config);

}  // namespace surfgrind::config
