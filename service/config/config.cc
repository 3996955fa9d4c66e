// Reading, checking and printing the daemon's TOML configuration.
#include <sys/stat.h>

#include <toml++/toml.h>
#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <thread>

#include "config_internal.h"
#include "surfgrind/config/config.h"
#include "surfgrind/config/modbus.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::config {
namespace {

namespace fs = std::filesystem;

// ---- The schema -------------------------------------------------------------------------------

// Integer keys and their ranges, one table for the file reader and for Validate (flags).
struct IntRange {
  int64_t lo, hi;
};
constexpr IntRange kMaxMessageMib{1, 2047};     // gRPC takes the limit as an int of bytes
constexpr IntRange kShutdownGraceS{1, 3600};    // the server waits at least 1 s; systemd's
                                                // TimeoutStopSec must cover it
constexpr IntRange kWorkers{0, 1024};           // 0 = one per core; beyond 1024 is a typo
constexpr IntRange kQueueCapacity{1, 1000000};  // 0 would refuse every job
constexpr IntRange kMaxAttempts{1, 1000};       // 1: a job interrupted by a crash is not rerun
constexpr IntRange kMaxFinishedJobs{0, 1000000000};
constexpr IntRange kMaxAgeDays{0, 36500};
constexpr IntRange kMaxProgramPoints{1, 100000000};
constexpr IntRange kMaxUploadMib{1, 16384};
constexpr IntRange kPort{0, 65535};
constexpr IntRange kBaseId{0, 0x7F8};               // an 11-bit block of 8: base_id + 7 <= 0x7FF
constexpr IntRange kExtendedBaseId{0, 0x1FFFFFF8};  // a 29-bit block of 8
constexpr IntRange kMaxCounterStep{1, 127};  // FrameLayout's: beyond half the counter's range,
                                             // a step forward and one back blur
// Keys whose limits are a driver's own (PollerConfig, BlockConfig, HandshakeServerConfig::
// Validate, which Validate runs and whose messages name the key): read as any int, so that the
// limit lives in one place and a value that does not fit an int is still refused, not cut.
constexpr IntRange kDriverInt{INT_MIN, INT_MAX};
// A unit quaternion read from a file: a few printed digits off is fine, a wrong value is not.
constexpr double kQuatNormTolerance = 1e-3;

struct TableSpec {
  std::string_view name;
  std::vector<std::string_view> keys;
};
const std::vector<TableSpec>& Tables() {
  static const std::vector<TableSpec> tables = {
      {"server",
       {"listen", "allow_insecure_remote", "max_message_mib", "reflection", "shutdown_grace_s"}},
      {"tls", {"cert_file", "key_file", "client_ca_file"}},
      {"auth", {"tokens_file", "tokens"}},
      {"workers", {"threads", "queue_capacity", "max_attempts"}},
      {"store", {"directory", "max_finished_jobs", "max_age_days"}},
      {"log", {"format", "level", "file"}},
      {"metrics", {"listen"}},
      {"release", {"link", "directory"}},
      {"limits", {"max_program_points", "max_upload_mib"}},
      {"cell_link",
       {"kind",
        "local_address",
        "local_port",
        "remote_address",
        "remote_port",
        "channel",
        "base_id",
        "extended_ids",
        "max_counter_step",
        "file",
        "host",
        "port",
        "device",
        "baud",
        "parity",
        "data_bits",
        "stop_bits",
        "rs485",
        "unit_id",
        "rate_hz",
        "response_timeout_ms",
        "byte_timeout_ms",
        "reconnect_min_ms",
        "reconnect_max_ms",
        "stale_periods",
        "realtime_priority",
        "pose_frame",
        "blocks"}},
      {"modbus_server",
       {"enabled", "bind_address", "port", "max_clients", "word_order", "heartbeat_period_ms",
        "plc_heartbeat_period_ms", "plc_stale_periods", "frame_timeout_ms", "idle_timeout_ms"}},
      {"calibration", {"mount", "x_tw", "x_bc", "x_bw", "x_tc"}},
  };
  return tables;
}
const std::vector<std::string_view> kTokenKeys = {"name", "role", "token"};
const std::vector<std::string_view> kLogFormats = {"text", "json"};
const std::vector<std::string_view> kLogLevels = {"trace", "debug",    "info", "warn",
                                                  "error", "critical", "off"};
const std::vector<std::string_view> kReleaseLinks = {"loopback", "directory"};
const std::vector<std::string_view> kCellLinkKinds = {
    "", "cannelloni", "socketcan", "loopback", "replay", "modbus-tcp", "modbus-rtu"};
const std::vector<std::string_view> kBlockKeys = {"start_address", "count", "function", "fields"};
const std::vector<std::string_view> kFieldKeys = {"name",       "offset", "type",
                                                  "word_order", "scale",  "unit"};
const std::vector<std::string_view> kMounts = {"part_on_robot", "wheel_on_robot"};
constexpr std::string_view kRedacted = "<redacted>";

// ---- Small helpers ----------------------------------------------------------------------------

std::string OneOf(const std::vector<std::string_view>& allowed) {
  std::string s;
  for (size_t i = 0; i < allowed.size(); ++i) {
    s += (i == 0 ? "" : i + 1 == allowed.size() ? " or " : ", ") + internal::Quoted(allowed[i]);
  }
  return s;
}

// Edit distance counting a swap of neighbours as one edit (optimal string alignment), since
// "levle" for "level" is as near a miss as a dropped letter.
size_t EditDistance(std::string_view a, std::string_view b) {
  std::vector<std::vector<size_t>> d(a.size() + 1, std::vector<size_t>(b.size() + 1));
  for (size_t i = 0; i <= a.size(); ++i) d[i][0] = i;
  for (size_t j = 0; j <= b.size(); ++j) d[0][j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    for (size_t j = 1; j <= b.size(); ++j) {
      d[i][j] = std::min(
          {d[i - 1][j] + 1, d[i][j - 1] + 1, d[i - 1][j - 1] + (a[i - 1] == b[j - 1] ? 0 : 1)});
      if (i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1]) {
        d[i][j] = std::min(d[i][j], d[i - 2][j - 2] + 1);
      }
    }
  }
  return d[a.size()][b.size()];
}

// The known names within a couple of typos of `name` (a third of its length at most).
std::vector<std::string> NearMisses(std::string_view name,
                                    const std::vector<std::string_view>& known) {
  std::vector<std::string> out;
  const size_t limit = std::max<size_t>(1, std::min<size_t>(3, name.size() / 3));
  for (const std::string_view k : known) {
    if (EditDistance(name, k) <= limit) out.emplace_back(k);
  }
  return out;
}

std::string DidYouMean(const std::vector<std::string>& candidates) {
  if (candidates.empty()) return "";
  std::string s = "; did you mean ";
  for (size_t i = 0; i < candidates.size(); ++i) {
    s += (i == 0 ? "" : " or ") + candidates[i];
  }
  return s + "?";
}

std::string TypeName(toml::node_type t) {
  switch (t) {
    case toml::node_type::table:
      return "a table";
    case toml::node_type::array:
      return "an array";
    case toml::node_type::string:
      return "a string";
    case toml::node_type::integer:
      return "an integer";
    case toml::node_type::floating_point:
      return "a floating-point number";
    case toml::node_type::boolean:
      return "a boolean";
    case toml::node_type::date:
      return "a date";
    case toml::node_type::time:
      return "a time";
    case toml::node_type::date_time:
      return "a date-time";
    case toml::node_type::none:
      break;
  }
  return "nothing";
}

void CheckRange(const std::string& where, int64_t v, IntRange r) {
  if (v < r.lo)
    ThrowInvalid(where, "must be >= " + std::to_string(r.lo) + ", got " + std::to_string(v));
  if (v > r.hi)
    ThrowInvalid(where, "must be <= " + std::to_string(r.hi) + ", got " + std::to_string(v));
}

void CheckOneOf(const std::string& where, const std::string& v,
                const std::vector<std::string_view>& allowed) {
  if (std::find(allowed.begin(), allowed.end(), v) == allowed.end()) {
    ThrowInvalid(where, "must be " + OneOf(allowed) + ", got " + internal::Quoted(v));
  }
}

fs::path Resolved(const std::string& text, const fs::path& base_dir) {
  fs::path p(text);
  if (!p.empty() && p.is_relative() && !base_dir.empty()) p = (base_dir / p).lexically_normal();
  return p;
}

// Reads a whole (small) file; nullopt when it cannot be opened or is not a regular file.
std::optional<std::string> ReadFile(const fs::path& path) {
  std::error_code ec;
  if (!fs::is_regular_file(path, ec)) return std::nullopt;
  std::ifstream in(path, std::ios::binary);
  if (!in) return std::nullopt;
  std::ostringstream text;
  text << in.rdbuf();
  if (in.bad()) return std::nullopt;
  return text.str();
}

// Why ReadFile failed: "does not exist", "is a directory", ...
std::string Unreadable(const fs::path& path) {
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (!fs::exists(st)) return "does not exist";
  if (fs::is_directory(st)) return "is a directory";
  if (!fs::is_regular_file(st)) return "is not a regular file";
  return "cannot be read by this user";
}

// The reason for a key that names an unreadable file.
std::string NamesUnreadable(const fs::path& path) {
  return "names " + path.string() + ", which " + Unreadable(path);
}

// ---- The TOML reader --------------------------------------------------------------------------

// Reads typed values out of parsed TOML; every error names `source: table.key`.
class Reader {
 public:
  Reader(std::string source, fs::path base_dir)
      : source_(std::move(source)), base_dir_(std::move(base_dir)) {}

  std::string Where(std::string_view path) const { return source_ + ": " + std::string(path); }

  // Unknown tables and keys, reported in file order with near misses suggested.
  void CheckUnknown(const toml::table& root) const {
    struct Unknown {
      toml::source_index line;
      std::string where, reason;
    };
    std::vector<Unknown> unknown;
    std::vector<std::string_view> table_names;
    for (const TableSpec& t : Tables()) table_names.push_back(t.name);
    for (auto&& [key, node] : root) {
      const auto spec = std::find_if(Tables().begin(), Tables().end(),
                                     [&](const TableSpec& t) { return t.name == key.str(); });
      const toml::source_index line = node.source().begin.line;
      if (spec == Tables().end()) {
        // A table key at the top (`listen = ...` above every [table]) suggests its table.
        std::vector<std::string> near;
        if (node.is_table()) {
          for (const std::string& n : NearMisses(key.str(), table_names))
            near.push_back("[" + n + "]");
        } else {
          for (const TableSpec& t : Tables()) {
            for (const std::string_view k : t.keys) {
              if (k == key.str()) near.push_back(std::string(t.name) + "." + std::string(k));
            }
          }
        }
        unknown.push_back(
            {line, Where(key.str()),
             std::string(node.is_table() ? "unknown table" : "unknown key") + DidYouMean(near)});
        continue;
      }
      const toml::table* t = node.as_table();
      if (t == nullptr) continue;  // the type error comes when the table is read
      for (auto&& [k, v] : *t) {
        if (std::find(spec->keys.begin(), spec->keys.end(), k.str()) != spec->keys.end()) continue;
        unknown.push_back({v.source().begin.line,
                           Where(std::string(spec->name) + "." + std::string(k.str())),
                           "unknown key" + DidYouMean(NearMisses(k.str(), spec->keys))});
      }
    }
    if (unknown.empty()) return;
    const auto first =
        std::min_element(unknown.begin(), unknown.end(),
                         [](const Unknown& a, const Unknown& b) { return a.line < b.line; });
    ThrowInvalid(first->where, first->reason);
  }

  // The table `name` at the top, nullptr when absent.
  const toml::table* Table(const toml::table& root, std::string_view name) const {
    const toml::node* n = root.get(name);
    if (n == nullptr) return nullptr;
    if (!n->is_table()) ThrowInvalid(Where(name), "must be a table, got " + TypeName(n->type()));
    return n->as_table();
  }

  const toml::node* Get(const toml::table* t, std::string_view path, std::string_view key,
                        toml::node_type type, const char* expected) const {
    if (t == nullptr) return nullptr;
    const toml::node* n = t->get(key);
    if (n == nullptr) return nullptr;
    if (n->type() != type) {
      ThrowInvalid(Where(path),
                   std::string("must be ") + expected + ", got " + TypeName(n->type()));
    }
    return n;
  }

  void String(const toml::table* t, std::string_view table, std::string_view key,
              std::string& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    if (const toml::node* n = Get(t, path, key, toml::node_type::string, "a string")) {
      out = n->as_string()->get();
    }
  }

  // A string naming a file or folder; "" means none, a relative path resolves against base_dir.
  void Path(const toml::table* t, std::string_view table, std::string_view key,
            fs::path& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    if (const toml::node* n = Get(t, path, key, toml::node_type::string, "a string (a path)")) {
      out = Resolved(n->as_string()->get(), base_dir_);
    }
  }

  void Bool(const toml::table* t, std::string_view table, std::string_view key, bool& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    if (const toml::node* n =
            Get(t, path, key, toml::node_type::boolean, "a boolean (true or false)")) {
      out = n->as_boolean()->get();
    }
  }

  template <typename T>
  void Int(const toml::table* t, std::string_view table, std::string_view key, IntRange range,
           T& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    if (const toml::node* n = Get(t, path, key, toml::node_type::integer, "an integer")) {
      const int64_t v = n->as_integer()->get();
      CheckRange(Where(path), v, range);
      out = static_cast<T>(v);
    }
  }

  // A number: a float, or an integer taken as it is.
  void Double(const toml::table* t, std::string_view table, std::string_view key,
              double& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    if (t == nullptr) return;
    const toml::node* n = t->get(key);
    if (n == nullptr) return;
    if (n->is_integer()) {
      out = static_cast<double>(n->as_integer()->get());
    } else if (n->is_floating_point()) {
      out = n->as_floating_point()->get();
    } else {
      ThrowInvalid(Where(path), "must be a number, got " + TypeName(n->type()));
    }
  }

  // The tables of an array of tables `path` ([[path]]), each with only `keys` and at least
  // `required`; `what` says what an element holds, for the type error.
  std::vector<const toml::table*> TableArray(const toml::node& node, const std::string& path,
                                             const std::vector<std::string_view>& keys,
                                             const std::vector<std::string_view>& required,
                                             const std::string& what) const {
    const toml::array* array = node.as_array();
    if (array == nullptr) {
      ThrowInvalid(Where(path), "must be an array of tables ([[" + path + "]] " + what + "), got " +
                                    TypeName(node.type()));
    }
    std::vector<const toml::table*> out;
    for (size_t i = 0; i < array->size(); ++i) {
      const std::string at = path + "[" + std::to_string(i) + "]";
      const toml::node& element = *array->get(i);
      const toml::table* t = element.as_table();
      if (t == nullptr) {
        ThrowInvalid(Where(at), "must be a table (" + what + "), got " + TypeName(element.type()));
      }
      for (auto&& [k, v] : *t) {
        if (std::find(keys.begin(), keys.end(), k.str()) == keys.end()) {
          ThrowInvalid(Where(at + "." + std::string(k.str())),
                       "unknown key" + DidYouMean(NearMisses(k.str(), keys)));
        }
      }
      for (const std::string_view k : required) {
        if (t->get(k) == nullptr) ThrowInvalid(Where(at + "." + std::string(k)), "is missing");
      }
      out.push_back(t);
    }
    return out;
  }

  // [[cell_link.blocks]] with their [[cell_link.blocks.fields]].
  std::vector<ModbusBlock> Blocks(const toml::node& node, const std::string& path) const {
    std::vector<ModbusBlock> out;
    const auto blocks = TableArray(node, path, kBlockKeys, {"start_address", "count", "fields"},
                                   "start_address, count, function, fields");
    for (size_t i = 0; i < blocks.size(); ++i) {
      const std::string at = path + "[" + std::to_string(i) + "]";
      ModbusBlock b;
      Int(blocks[i], at, "start_address", kDriverInt, b.start_address);
      Int(blocks[i], at, "count", kDriverInt, b.count);
      String(blocks[i], at, "function", b.function);
      const auto fields =
          TableArray(*blocks[i]->get("fields"), at + ".fields", kFieldKeys,
                     {"name", "offset", "type"}, "name, offset, type, word_order, scale, unit");
      for (size_t j = 0; j < fields.size(); ++j) {
        const std::string fat = at + ".fields[" + std::to_string(j) + "]";
        ModbusField f;
        String(fields[j], fat, "name", f.name);
        Int(fields[j], fat, "offset", kDriverInt, f.offset);
        String(fields[j], fat, "type", f.type);
        String(fields[j], fat, "word_order", f.word_order);
        Double(fields[j], fat, "scale", f.scale);
        String(fields[j], fat, "unit", f.unit);
        b.fields.push_back(std::move(f));
      }
      out.push_back(std::move(b));
    }
    return out;
  }

  // A transform [x, y, z, qw, qx, qy, qz]: seven numbers (integers are taken as they are).
  void Transform(const toml::table* t, std::string_view table, std::string_view key,
                 DaemonConfig::Transform& out) const {
    const std::string path = std::string(table) + "." + std::string(key);
    const toml::node* n = Get(t, path, key, toml::node_type::array,
                              "an array [x, y, z, qw, qx, qy, qz] (mm, unit quaternion)");
    if (n == nullptr) return;
    const toml::array& a = *n->as_array();
    if (a.size() != out.size()) {
      ThrowInvalid(Where(path), "must have 7 numbers [x, y, z, qw, qx, qy, qz], got " +
                                    std::to_string(a.size()));
    }
    for (size_t i = 0; i < a.size(); ++i) {
      const toml::node& e = *a.get(i);
      if (e.is_integer()) {
        out[i] = static_cast<double>(e.as_integer()->get());
      } else if (e.is_floating_point()) {
        out[i] = e.as_floating_point()->get();
      } else {
        ThrowInvalid(Where(path + "[" + std::to_string(i) + "]"),
                     "must be a number, got " + TypeName(e.type()));
      }
    }
  }

  // An array of {name, role, token} tables; `path` is "auth.tokens" or "tokens".
  std::vector<TokenEntry> Tokens(const toml::node& node, const std::string& path) const {
    const toml::array* array = node.as_array();
    if (array == nullptr) {
      ThrowInvalid(Where(path), "must be an array of tables ([[" + path +
                                    "]] name, role, token), got " + TypeName(node.type()));
    }
    std::vector<TokenEntry> out;
    for (size_t i = 0; i < array->size(); ++i) {
      const std::string at = path + "[" + std::to_string(i) + "]";
      const toml::node& element = *array->get(i);
      const toml::table* t = element.as_table();
      if (t == nullptr) {
        ThrowInvalid(Where(at),
                     "must be a table with name, role and token, got " + TypeName(element.type()));
      }
      for (auto&& [k, v] : *t) {
        if (std::find(kTokenKeys.begin(), kTokenKeys.end(), k.str()) == kTokenKeys.end()) {
          ThrowInvalid(Where(at + "." + std::string(k.str())),
                       "unknown key" + DidYouMean(NearMisses(k.str(), kTokenKeys)));
        }
      }
      for (const std::string_view k : kTokenKeys) {
        if (t->get(k) == nullptr) ThrowInvalid(Where(at + "." + std::string(k)), "is missing");
      }
      TokenEntry e;
      String(t, at, "name", e.name);
      String(t, at, "token", e.token);
      std::string role;
      String(t, at, "role", role);
      const std::optional<Role> r = ParseRole(role);
      if (!r) {
        ThrowInvalid(Where(at + ".role"), "must be " + OneOf({"viewer", "operator", "controller"}) +
                                              ", got " + internal::Quoted(role));
      }
      e.role = *r;
      out.push_back(std::move(e));
    }
    return out;
  }

 private:
  std::string source_;
  fs::path base_dir_;
};

toml::table ParseToml(std::string_view text, const std::string& source) {
  try {
    return toml::parse(text, std::string_view(source));
  } catch (const toml::parse_error& e) {
    const toml::source_position at = e.source().begin;
    ThrowInvalid(source + ":" + std::to_string(at.line) + ":" + std::to_string(at.column),
                 "TOML syntax error: " + std::string(e.description()));
  }
}

// The [[tokens]] of a tokens file. `where` names the auth.tokens_file key that points at it.
std::vector<TokenEntry> ReadTokensFile(const fs::path& path, const std::string& where) {
  const std::optional<std::string> text = ReadFile(path);
  if (!text) ThrowInvalid(where, NamesUnreadable(path));
  const std::string source = path.string();
  const toml::table root = ParseToml(*text, source);
  const Reader reader(source, path.parent_path());
  for (auto&& [k, v] : root) {
    if (k.str() != "tokens") {
      ThrowInvalid(reader.Where(k.str()),
                   "unknown key; a tokens file holds [[tokens]] entries (name, role, token) only" +
                       DidYouMean(NearMisses(k.str(), {"tokens"})));
    }
  }
  std::vector<TokenEntry> tokens;
  if (const toml::node* n = root.get("tokens")) tokens = reader.Tokens(*n, "tokens");
  if (tokens.empty()) {
    ThrowInvalid(where, "names " + source +
                            ", which holds no [[tokens]]; an empty list would turn authentication "
                            "off (remove auth.tokens_file for the loopback development mode)");
  }
  return tokens;
}

// ---- Checks -----------------------------------------------------------------------------------

// One token's own rules; `at` is "<file>: auth.tokens[0]" or "<tokens file>: tokens[0]".
void CheckToken(const TokenEntry& t, const std::string& at) {
  if (t.name.empty()) ThrowInvalid(at + ".name", "must not be empty");
  if (t.name.size() > 64) {
    ThrowInvalid(at + ".name", "has " + std::to_string(t.name.size()) + " characters, at most 64");
  }
  for (const unsigned char c : t.name) {
    if (std::isalnum(c) == 0 && c != '.' && c != '_' && c != '@' && c != '-') {
      ThrowInvalid(at + ".name", internal::Quoted(t.name) +
                                     " has a character other than letters, digits and . _ @ -");
    }
  }
  // Never print the secret, not even a wrong one.
  if (t.token == kRedacted) {
    ThrowInvalid(at + ".token",
                 "is the \"<redacted>\" placeholder that --print-config writes; put the real "
                 "token here");
  }
  if (t.token.size() < 16 || t.token.size() > 512) {
    ThrowInvalid(at + ".token", "has " + std::to_string(t.token.size()) +
                                    " characters, expected 16 to 512 (e.g. openssl rand -hex 32)");
  }
  for (const unsigned char c : t.token) {
    if (c < 0x21 || c > 0x7e) {
      ThrowInvalid(at + ".token",
                   "has a space, a control or a non-ASCII character; it travels in an HTTP header "
                   "(printable ASCII only)");
    }
  }
}

void CheckTokens(const DaemonConfig& c) {
  struct Ref {
    const TokenEntry* entry;
    std::string at;
  };
  std::vector<Ref> refs;
  for (size_t i = 0; i < c.tokens.size(); ++i) {
    refs.push_back({&c.tokens[i], c.origins.Where("auth.tokens[" + std::to_string(i) + "]")});
  }
  for (size_t i = 0; i < c.file_tokens.size(); ++i) {
    refs.push_back(
        {&c.file_tokens[i], c.tokens_file.string() + ": tokens[" + std::to_string(i) + "]"});
  }
  for (size_t i = 0; i < refs.size(); ++i) {
    CheckToken(*refs[i].entry, refs[i].at);
    for (size_t j = 0; j < i; ++j) {
      if (refs[j].entry->token == refs[i].entry->token) {
        ThrowInvalid(refs[i].at + ".token", "is the same secret as " + refs[j].at + " (" +
                                                internal::Quoted(refs[j].entry->name) +
                                                "); each secret maps to one role");
      }
    }
  }
}

// A transform [x, y, z, qw, qx, qy, qz]: finite, and the quaternion of unit length.
void CheckTransform(const std::string& where, const DaemonConfig::Transform& x) {
  for (size_t i = 0; i < x.size(); ++i) {
    if (!std::isfinite(x[i])) {
      ThrowInvalid(where, "element " + std::to_string(i) + " is not a finite number");
    }
  }
  const double norm = std::sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
  if (std::abs(norm - 1.0) > kQuatNormTolerance) {
    char buf[160];
    std::snprintf(buf, sizeof buf,
                  "has a quaternion [qw, qx, qy, qz] of norm %.6g, expected 1 +- %g (a unit "
                  "quaternion)",
                  norm, kQuatNormTolerance);
    ThrowInvalid(where, buf);
  }
}

// Each key's own rules: what ParseConfig checks for the file and Validate again for flags.
void CheckKeys(const DaemonConfig& c) {
  const Origins& o = c.origins;
  ParseListenAddress(c.listen, o.Where("server.listen"));
  CheckRange(o.Where("server.max_message_mib"), c.max_message_mib, kMaxMessageMib);
  CheckRange(o.Where("server.shutdown_grace_s"), c.shutdown_grace_s, kShutdownGraceS);
  CheckTokens(c);
  CheckRange(o.Where("workers.threads"), c.workers, kWorkers);
  CheckRange(o.Where("workers.queue_capacity"), c.queue_capacity, kQueueCapacity);
  CheckRange(o.Where("workers.max_attempts"), c.max_attempts, kMaxAttempts);
  if (c.store_dir.empty()) {
    ThrowInvalid(o.Where("store.directory"), "must not be empty (the job store's folder)");
  }
  CheckRange(o.Where("store.max_finished_jobs"), c.max_finished_jobs, kMaxFinishedJobs);
  CheckRange(o.Where("store.max_age_days"), c.max_age_days, kMaxAgeDays);
  CheckOneOf(o.Where("log.format"), c.log_format, kLogFormats);
  CheckOneOf(o.Where("log.level"), c.log_level, kLogLevels);
  if (!c.metrics_listen.empty()) {
    const ListenAddress m = ParseListenAddress(c.metrics_listen, o.Where("metrics.listen"));
    if (m.kind != ListenAddress::Kind::kTcp) {
      ThrowInvalid(o.Where("metrics.listen"),
                   "must be host:port (Prometheus scrapes over TCP), or \"\" for no metrics");
    }
  }
  CheckOneOf(o.Where("release.link"), c.release_link, kReleaseLinks);
  CheckRange(o.Where("limits.max_program_points"), c.max_program_points, kMaxProgramPoints);
  CheckRange(o.Where("limits.max_upload_mib"), c.max_upload_mib, kMaxUploadMib);
  CheckOneOf(o.Where("cell_link.kind"), c.cell_link_kind, kCellLinkKinds);
  CheckRange(o.Where("cell_link.local_port"), c.cell_link_local_port, kPort);
  CheckRange(o.Where("cell_link.remote_port"), c.cell_link_remote_port, kPort);
  CheckRange(o.Where("cell_link.base_id"), c.cell_link_base_id,
             c.cell_link_extended_ids ? kExtendedBaseId : kBaseId);
  CheckRange(o.Where("cell_link.max_counter_step"), c.cell_link_max_counter_step, kMaxCounterStep);
  if (c.cell_link_base_id % 8 != 0) {
    ThrowInvalid(o.Where("cell_link.base_id"),
                 "must be a multiple of 8 (the block of 8 ids shares one filter), got " +
                     std::to_string(c.cell_link_base_id));
  }
  ModbusServerConfigOf(c);  // HandshakeServerConfig::Validate, naming the modbus_server key
  CheckOneOf(o.Where("calibration.mount"), c.calibration_mount, kMounts);
  CheckTransform(o.Where("calibration.x_tw"), c.calibration_x_tw);
  CheckTransform(o.Where("calibration.x_bc"), c.calibration_x_bc);
  CheckTransform(o.Where("calibration.x_bw"), c.calibration_x_bw);
  CheckTransform(o.Where("calibration.x_tc"), c.calibration_x_tc);
}

bool IsWildcard(const ListenAddress& a) { return a.host == "0.0.0.0" || a.host == "::"; }

// The rules between the cell_link keys: the kind's own keys set, every other at its default (a
// key the kind does not use is a mistake, not something to ignore); a Modbus kind's map passes
// the poller's own validation.
void CheckCellLink(const DaemonConfig& c) {
  const Origins& o = c.origins;
  const DaemonConfig d;
  const std::string& kind = c.cell_link_kind;
  const std::string for_kind = kind.empty() ? "no cell link (cell_link.kind = \"\")"
                                            : "cell_link.kind = " + internal::Quoted(kind);
  const auto unused = [&](bool differs, const char* key) {
    if (differs) ThrowInvalid(o.Where(key), "is set but " + for_kind + " does not use it");
  };
  const bool cannelloni = kind == "cannelloni", socketcan = kind == "socketcan",
             loopback = kind == "loopback", replay = kind == "replay";
  const bool tcp = kind == "modbus-tcp", rtu = kind == "modbus-rtu";
  const bool can = cannelloni || socketcan || loopback || replay, modbus = tcp || rtu;
  if (cannelloni) {
    if (c.cell_link_remote_address.empty()) {
      ThrowInvalid(o.Where("cell_link.remote_address"),
                   "is empty but cell_link.kind is \"cannelloni\"; name the peer's IPv4 address");
    }
    if (c.cell_link_remote_port == 0) {
      ThrowInvalid(o.Where("cell_link.remote_port"),
                   "is 0 but cell_link.kind is \"cannelloni\"; name the port the peer listens on");
    }
  } else {
    unused(c.cell_link_local_address != d.cell_link_local_address, "cell_link.local_address");
    unused(c.cell_link_local_port != d.cell_link_local_port, "cell_link.local_port");
    unused(c.cell_link_remote_address != d.cell_link_remote_address, "cell_link.remote_address");
    unused(c.cell_link_remote_port != d.cell_link_remote_port, "cell_link.remote_port");
  }
  if (socketcan && c.cell_link_channel.empty()) {
    ThrowInvalid(o.Where("cell_link.channel"),
                 "is empty but cell_link.kind is \"socketcan\"; name the interface (\"can0\")");
  }
  if (loopback && c.cell_link_channel.empty()) {
    ThrowInvalid(o.Where("cell_link.channel"),
                 "is empty but cell_link.kind is \"loopback\"; name the in-process bus");
  }
  if (!socketcan && !loopback) {
    unused(c.cell_link_channel != d.cell_link_channel, "cell_link.channel");
  }
  if (!can) {
    unused(c.cell_link_base_id != d.cell_link_base_id, "cell_link.base_id");
    unused(c.cell_link_extended_ids != d.cell_link_extended_ids, "cell_link.extended_ids");
    unused(c.cell_link_max_counter_step != d.cell_link_max_counter_step,
           "cell_link.max_counter_step");
  }
  if (replay) {
    if (c.cell_link_file.empty()) {
      ThrowInvalid(o.Where("cell_link.file"),
                   "is empty but cell_link.kind is \"replay\"; name the candump -L log to play");
    }
    std::error_code ec;
    if (!fs::is_regular_file(c.cell_link_file, ec) || !std::ifstream(c.cell_link_file)) {
      ThrowInvalid(o.Where("cell_link.file"), NamesUnreadable(c.cell_link_file));
    }
  } else {
    unused(c.cell_link_file != d.cell_link_file, "cell_link.file");
  }
  if (!tcp) {
    unused(c.cell_link_host != d.cell_link_host, "cell_link.host");
    unused(c.cell_link_port != d.cell_link_port, "cell_link.port");
  }
  if (!rtu) {
    unused(c.cell_link_device != d.cell_link_device, "cell_link.device");
    unused(c.cell_link_baud != d.cell_link_baud, "cell_link.baud");
    unused(c.cell_link_parity != d.cell_link_parity, "cell_link.parity");
    unused(c.cell_link_data_bits != d.cell_link_data_bits, "cell_link.data_bits");
    unused(c.cell_link_stop_bits != d.cell_link_stop_bits, "cell_link.stop_bits");
    unused(c.cell_link_rs485 != d.cell_link_rs485, "cell_link.rs485");
  }
  if (modbus) {
    ModbusPollerConfigOf(c);  // PollerConfig::Validate, naming the cell_link key
    return;
  }
  unused(c.cell_link_unit_id != d.cell_link_unit_id, "cell_link.unit_id");
  unused(c.cell_link_rate_hz != d.cell_link_rate_hz, "cell_link.rate_hz");
  unused(c.cell_link_response_timeout_ms != d.cell_link_response_timeout_ms,
         "cell_link.response_timeout_ms");
  unused(c.cell_link_byte_timeout_ms != d.cell_link_byte_timeout_ms, "cell_link.byte_timeout_ms");
  unused(c.cell_link_reconnect_min_ms != d.cell_link_reconnect_min_ms,
         "cell_link.reconnect_min_ms");
  unused(c.cell_link_reconnect_max_ms != d.cell_link_reconnect_max_ms,
         "cell_link.reconnect_max_ms");
  unused(c.cell_link_stale_periods != d.cell_link_stale_periods, "cell_link.stale_periods");
  unused(c.cell_link_realtime_priority != d.cell_link_realtime_priority,
         "cell_link.realtime_priority");
  unused(c.cell_link_pose_frame != d.cell_link_pose_frame, "cell_link.pose_frame");
  unused(c.cell_link_blocks != d.cell_link_blocks, "cell_link.blocks");
}

// [modbus_server], enabled: beyond loopback only when the operator said so (Modbus TCP has no
// authentication, and the handshake validates and releases programs), and on a port of its own.
void CheckModbusServer(const DaemonConfig& c) {
  if (!c.modbus_server_enabled) return;
  const Origins& o = c.origins;
  const std::string port = std::to_string(c.modbus_server_port);
  if (!IsLoopback(c.modbus_server_bind_address + ":" + port) && !c.allow_insecure_remote) {
    ThrowInvalid(o.Where("modbus_server.bind_address"),
                 internal::Quoted(c.modbus_server_bind_address) +
                     " is beyond loopback; Modbus TCP has no authentication, so anyone who "
                     "reaches the port could validate and release programs. To serve the PLC "
                     "there anyway (an isolated cell network), set server.allow_insecure_remote "
                     "= true or pass --allow-insecure-remote");
  }
  if (c.modbus_server_port == 0) return;
  const ListenAddress m{ListenAddress::Kind::kTcp, c.modbus_server_bind_address, false,
                        c.modbus_server_port, ""};
  for (const auto& [key, text] :
       {std::pair<const char*, const std::string&>{"server.listen", c.listen},
        {"metrics.listen", c.metrics_listen}}) {
    if (text.empty()) continue;
    const ListenAddress a = ParseListenAddress(text, o.Where(key));
    if (a.kind == ListenAddress::Kind::kTcp && a.port == m.port &&
        (a.host == m.host || IsWildcard(a) || IsWildcard(m))) {
      ThrowInvalid(o.Where("modbus_server.port"),
                   port + " is the port of " + key + " (" + internal::Quoted(text) +
                       "); the Modbus server needs a port of its own");
    }
  }
}

// Only the mount's transforms may differ from identity.
void CheckCalibration(const DaemonConfig& c) {
  const Origins& o = c.origins;
  const bool part = c.calibration_mount == "part_on_robot";
  const std::string mount = "calibration.mount = " + internal::Quoted(c.calibration_mount);
  const auto unused = [&](const DaemonConfig::Transform& x, const char* key, const char* use) {
    if (x != DaemonConfig::kIdentity) {
      ThrowInvalid(o.Where(key), "is set but " + mount + " does not use it (it uses " + use + ")");
    }
  };
  if (part) {
    unused(c.calibration_x_bw, "calibration.x_bw", "x_tw and x_bc");
    unused(c.calibration_x_tc, "calibration.x_tc", "x_tw and x_bc");
  } else {
    unused(c.calibration_x_tw, "calibration.x_tw", "x_bw and x_tc");
    unused(c.calibration_x_bc, "calibration.x_bc", "x_bw and x_tc");
  }
}

// A PEM file named by `key`: readable and holding the block `kind` expects.
void CheckPemFile(const DaemonConfig& c, const std::string& key, const fs::path& path,
                  bool private_key) {
  const std::string where = c.origins.Where(key);
  const std::optional<std::string> text = ReadFile(path);
  if (!text) ThrowInvalid(where, NamesUnreadable(path));
  if (private_key) {
    if (text->find("-----BEGIN ENCRYPTED PRIVATE KEY-----") != std::string::npos ||
        text->find("Proc-Type: 4,ENCRYPTED") != std::string::npos) {
      ThrowInvalid(where, "names " + path.string() +
                              ", an encrypted private key; gRPC needs it unencrypted (openssl pkey "
                              "-in encrypted.key -out server.key)");
    }
    const size_t begin = text->find("-----BEGIN ");
    if (begin == std::string::npos || text->find("PRIVATE KEY-----", begin) == std::string::npos) {
      ThrowInvalid(where, "names " + path.string() + ", which holds no PEM private key");
    }
  } else if (text->find("-----BEGIN CERTIFICATE-----") == std::string::npos) {
    ThrowInvalid(where, "names " + path.string() + ", which holds no PEM certificate");
  }
}

// TOML basic string with the escapes the spec requires.
std::string TomlString(std::string_view s) {
  std::string out = "\"";
  for (const char ch : s) {
    const auto c = static_cast<unsigned char>(ch);
    switch (ch) {
      case '"':
        out += "\\\"";
        break;
      case '\\':
        out += "\\\\";
        break;
      case '\n':
        out += "\\n";
        break;
      case '\t':
        out += "\\t";
        break;
      case '\r':
        out += "\\r";
        break;
      default:
        if (c < 0x20 || c == 0x7f) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04X", c);
          out += buf;
        } else {
          out += ch;
        }
    }
  }
  return out + "\"";
}

}  // namespace

namespace internal {

std::string Quoted(std::string_view s) { return TomlString(s); }

}  // namespace internal

std::string Origins::Where(const std::string& key) const {
  if (const auto it = by_key.find(key); it != by_key.end()) return it->second;
  return file.empty() ? key : file + ": " + key;
}

DaemonConfig ParseConfig(std::string_view toml_text, const std::string& source_name,
                         const fs::path& base_dir) {
  const toml::table root = ParseToml(toml_text, source_name);
  const Reader r(source_name, base_dir);
  r.CheckUnknown(root);

  DaemonConfig c;
  c.origins.file = source_name;
  const toml::table* t = r.Table(root, "server");
  r.String(t, "server", "listen", c.listen);
  r.Bool(t, "server", "allow_insecure_remote", c.allow_insecure_remote);
  r.Int(t, "server", "max_message_mib", kMaxMessageMib, c.max_message_mib);
  r.Bool(t, "server", "reflection", c.reflection);
  r.Int(t, "server", "shutdown_grace_s", kShutdownGraceS, c.shutdown_grace_s);

  t = r.Table(root, "tls");
  r.Path(t, "tls", "cert_file", c.tls_cert_file);
  r.Path(t, "tls", "key_file", c.tls_key_file);
  r.Path(t, "tls", "client_ca_file", c.tls_client_ca_file);

  t = r.Table(root, "auth");
  r.Path(t, "auth", "tokens_file", c.tokens_file);
  if (t != nullptr && t->get("tokens") != nullptr)
    c.tokens = r.Tokens(*t->get("tokens"), "auth.tokens");

  t = r.Table(root, "workers");
  r.Int(t, "workers", "threads", kWorkers, c.workers);
  r.Int(t, "workers", "queue_capacity", kQueueCapacity, c.queue_capacity);
  r.Int(t, "workers", "max_attempts", kMaxAttempts, c.max_attempts);

  t = r.Table(root, "store");
  r.Path(t, "store", "directory", c.store_dir);
  r.Int(t, "store", "max_finished_jobs", kMaxFinishedJobs, c.max_finished_jobs);
  r.Int(t, "store", "max_age_days", kMaxAgeDays, c.max_age_days);

  t = r.Table(root, "log");
  r.String(t, "log", "format", c.log_format);
  r.String(t, "log", "level", c.log_level);
  r.Path(t, "log", "file", c.log_file);

  t = r.Table(root, "metrics");
  r.String(t, "metrics", "listen", c.metrics_listen);

  t = r.Table(root, "release");
  r.String(t, "release", "link", c.release_link);
  r.Path(t, "release", "directory", c.release_dir);

  t = r.Table(root, "limits");
  r.Int(t, "limits", "max_program_points", kMaxProgramPoints, c.max_program_points);
  r.Int(t, "limits", "max_upload_mib", kMaxUploadMib, c.max_upload_mib);

  t = r.Table(root, "cell_link");
  r.String(t, "cell_link", "kind", c.cell_link_kind);
  r.String(t, "cell_link", "local_address", c.cell_link_local_address);
  r.Int(t, "cell_link", "local_port", kPort, c.cell_link_local_port);
  r.String(t, "cell_link", "remote_address", c.cell_link_remote_address);
  r.Int(t, "cell_link", "remote_port", kPort, c.cell_link_remote_port);
  r.String(t, "cell_link", "channel", c.cell_link_channel);
  r.Int(t, "cell_link", "base_id", kDriverInt, c.cell_link_base_id);  // range: by extended_ids
  r.Bool(t, "cell_link", "extended_ids", c.cell_link_extended_ids);
  r.Int(t, "cell_link", "max_counter_step", kDriverInt, c.cell_link_max_counter_step);
  r.Path(t, "cell_link", "file", c.cell_link_file);
  r.String(t, "cell_link", "host", c.cell_link_host);
  r.Int(t, "cell_link", "port", kDriverInt, c.cell_link_port);
  r.String(t, "cell_link", "device", c.cell_link_device);
  r.Int(t, "cell_link", "baud", kDriverInt, c.cell_link_baud);
  r.String(t, "cell_link", "parity", c.cell_link_parity);
  r.Int(t, "cell_link", "data_bits", kDriverInt, c.cell_link_data_bits);
  r.Int(t, "cell_link", "stop_bits", kDriverInt, c.cell_link_stop_bits);
  r.Bool(t, "cell_link", "rs485", c.cell_link_rs485);
  r.Int(t, "cell_link", "unit_id", kDriverInt, c.cell_link_unit_id);
  r.Double(t, "cell_link", "rate_hz", c.cell_link_rate_hz);
  r.Int(t, "cell_link", "response_timeout_ms", kDriverInt, c.cell_link_response_timeout_ms);
  r.Int(t, "cell_link", "byte_timeout_ms", kDriverInt, c.cell_link_byte_timeout_ms);
  r.Int(t, "cell_link", "reconnect_min_ms", kDriverInt, c.cell_link_reconnect_min_ms);
  r.Int(t, "cell_link", "reconnect_max_ms", kDriverInt, c.cell_link_reconnect_max_ms);
  r.Int(t, "cell_link", "stale_periods", kDriverInt, c.cell_link_stale_periods);
  r.Int(t, "cell_link", "realtime_priority", kDriverInt, c.cell_link_realtime_priority);
  r.String(t, "cell_link", "pose_frame", c.cell_link_pose_frame);
  if (t != nullptr && t->get("blocks") != nullptr) {
    c.cell_link_blocks = r.Blocks(*t->get("blocks"), "cell_link.blocks");
  }

  t = r.Table(root, "modbus_server");
  r.Bool(t, "modbus_server", "enabled", c.modbus_server_enabled);
  r.String(t, "modbus_server", "bind_address", c.modbus_server_bind_address);
  r.Int(t, "modbus_server", "port", kDriverInt, c.modbus_server_port);
  r.Int(t, "modbus_server", "max_clients", kDriverInt, c.modbus_server_max_clients);
  r.String(t, "modbus_server", "word_order", c.modbus_server_word_order);
  r.Int(t, "modbus_server", "heartbeat_period_ms", kDriverInt, c.modbus_server_heartbeat_period_ms);
  r.Int(t, "modbus_server", "plc_heartbeat_period_ms", kDriverInt,
        c.modbus_server_plc_heartbeat_period_ms);
  r.Int(t, "modbus_server", "plc_stale_periods", kDriverInt, c.modbus_server_plc_stale_periods);
  r.Int(t, "modbus_server", "frame_timeout_ms", kDriverInt, c.modbus_server_frame_timeout_ms);
  r.Int(t, "modbus_server", "idle_timeout_ms", kDriverInt, c.modbus_server_idle_timeout_ms);

  t = r.Table(root, "calibration");
  r.String(t, "calibration", "mount", c.calibration_mount);
  r.Transform(t, "calibration", "x_tw", c.calibration_x_tw);
  r.Transform(t, "calibration", "x_bc", c.calibration_x_bc);
  r.Transform(t, "calibration", "x_bw", c.calibration_x_bw);
  r.Transform(t, "calibration", "x_tc", c.calibration_x_tc);

  if (!c.tokens_file.empty()) {
    c.file_tokens = ReadTokensFile(c.tokens_file, c.origins.Where("auth.tokens_file"));
  }
  CheckKeys(c);
  return c;
}

DaemonConfig LoadConfig(const fs::path& file) {
  const std::optional<std::string> text = ReadFile(file);
  if (!text) {
    throw Error(ErrorCode::kNotFound, file.string(), "the config file " + Unreadable(file));
  }
  std::error_code ec;
  const fs::path base_dir = fs::absolute(file, ec).parent_path();
  return ParseConfig(*text, file.string(), base_dir);
}

void Validate(const DaemonConfig& c) {
  CheckKeys(c);
  CheckCellLink(c);
  CheckModbusServer(c);
  CheckCalibration(c);
  const Origins& o = c.origins;

  // TLS: a certificate without its key (or the reverse) is a half-done setup, never "no TLS".
  const bool has_cert = !c.tls_cert_file.empty(), has_key = !c.tls_key_file.empty();
  if (has_cert != has_key) {
    ThrowInvalid(o.Where(has_cert ? "tls.key_file" : "tls.cert_file"),
                 std::string("is empty but ") + (has_cert ? "tls.cert_file" : "tls.key_file") +
                     " is set; TLS needs both (or neither)");
  }
  if (!c.tls_client_ca_file.empty() && !has_cert) {
    ThrowInvalid(o.Where("tls.client_ca_file"),
                 "is set but tls.cert_file and tls.key_file are not; mTLS needs the server's "
                 "certificate and key too");
  }
  if (has_cert) {
    CheckPemFile(c, "tls.cert_file", c.tls_cert_file, false);
    CheckPemFile(c, "tls.key_file", c.tls_key_file, true);
  }
  if (!c.tls_client_ca_file.empty()) {
    CheckPemFile(c, "tls.client_ca_file", c.tls_client_ca_file, false);
  }
  if (!c.tokens_file.empty() && c.file_tokens.empty()) {
    ThrowInvalid(o.Where("auth.tokens_file"),
                 "names " + c.tokens_file.string() +
                     ", whose [[tokens]] were not read or are none; an empty list would turn "
                     "authentication off");
  }

  // Beyond loopback, anyone who can reach the port could submit and release programs.
  if (!IsLoopback(c.listen) && !c.allow_insecure_remote && (!has_cert || !AuthRequired(c))) {
    const std::string missing = !has_cert && !AuthRequired(c) ? "TLS and tokens"
                                : !has_cert                   ? "TLS"
                                                              : "tokens";
    ThrowInvalid(o.Where("server.listen"),
                 internal::Quoted(c.listen) +
                     " is beyond loopback, which needs TLS (tls.cert_file and tls.key_file) and "
                     "tokens (auth.tokens or auth.tokens_file); missing: " +
                     missing +
                     ". To listen anyway, insecurely (anyone who reaches the port can "
                     "submit and release programs), set server.allow_insecure_remote = true or "
                     "pass --allow-insecure-remote");
  }

  if (!c.metrics_listen.empty()) {
    const ListenAddress s = ParseListenAddress(c.listen, o.Where("server.listen"));
    const ListenAddress m = ParseListenAddress(c.metrics_listen, o.Where("metrics.listen"));
    if (s.kind == ListenAddress::Kind::kTcp && s.port != 0 && s.port == m.port &&
        (s.host == m.host || IsWildcard(s) || IsWildcard(m))) {
      ThrowInvalid(o.Where("metrics.listen"),
                   internal::Quoted(c.metrics_listen) + " takes the port " +
                       std::to_string(m.port) + " that server.listen (" +
                       internal::Quoted(c.listen) + ") uses; the metrics need a port of their own");
    }
  }

  std::error_code ec;
  if (fs::exists(c.store_dir, ec) && !fs::is_directory(c.store_dir, ec)) {
    ThrowInvalid(o.Where("store.directory"),
                 "names " + c.store_dir.string() + ", which is not a directory");
  }
  if (!c.log_file.empty()) {
    const fs::path parent = fs::absolute(c.log_file, ec).parent_path();
    if (!fs::is_directory(parent, ec)) {
      ThrowInvalid(o.Where("log.file"), "names " + c.log_file.string() + ", but its folder " +
                                            parent.string() + " does not exist");
    }
    if (fs::is_directory(c.log_file, ec)) {
      ThrowInvalid(o.Where("log.file"), "names " + c.log_file.string() + ", which is a directory");
    }
  }

  if (c.release_link == "directory") {
    if (c.release_dir.empty()) {
      ThrowInvalid(o.Where("release.directory"),
                   "is empty but release.link is \"directory\"; name the folder the robot "
                   "controller reads released programs from");
    }
    if (!fs::is_directory(c.release_dir, ec)) {
      ThrowInvalid(o.Where("release.directory"),
                   "names " + c.release_dir.string() + ", which is not an existing directory");
    }
  } else if (!c.release_dir.empty()) {
    // Most likely a link left at "loopback" by mistake: releases would reach no robot.
    ThrowInvalid(o.Where("release.directory"),
                 "is set but release.link is " + internal::Quoted(c.release_link) +
                     ", which does not use it; set release.link = \"directory\" or clear the "
                     "directory");
  }
}

std::vector<std::string> Warnings(const DaemonConfig& c) {
  std::vector<std::string> w;
  const bool loopback = IsLoopback(c.listen);
  const bool tls = !c.tls_cert_file.empty();
  if (!AuthRequired(c)) {
    w.push_back(loopback ? "no auth tokens are configured: every local caller of " + c.listen +
                               " has every role (loopback development mode)"
                         : "no auth tokens are configured: everyone who reaches " + c.listen +
                               " has every role (server.allow_insecure_remote)");
  }
  if (!loopback && !tls) {
    w.push_back("the API on " + c.listen +
                " is plain text beyond loopback: tokens and programs cross the network "
                "unencrypted (server.allow_insecure_remote)");
  }
  const bool modbus_remote =
      c.modbus_server_enabled &&
      !IsLoopback(c.modbus_server_bind_address + ":" + std::to_string(c.modbus_server_port));
  if (loopback && c.allow_insecure_remote && !modbus_remote) {
    w.push_back("server.allow_insecure_remote has no effect: " + c.listen + " is loopback");
  }
  if (!c.metrics_listen.empty() && !IsLoopback(c.metrics_listen)) {
    w.push_back("metrics.listen " + c.metrics_listen +
                " is beyond loopback: /metrics is plain HTTP without authentication");
  }
  if (modbus_remote) {
    w.push_back("modbus_server.bind_address " + c.modbus_server_bind_address +
                " is beyond loopback: whoever reaches port " +
                std::to_string(c.modbus_server_port) +
                " can validate and release programs (Modbus TCP has no authentication; "
                "server.allow_insecure_remote)");
  }
  const auto world_readable = [](const fs::path& p) {
    struct stat st {};
    return !p.empty() && ::stat(p.c_str(), &st) == 0 && (st.st_mode & S_IROTH) != 0;
  };
  if (world_readable(c.tokens_file)) {
    w.push_back("auth.tokens_file " + c.tokens_file.string() +
                " is readable by every user; chmod 0640 (group of the daemon) or 0600");
  }
  if (world_readable(c.tls_key_file)) {
    w.push_back("tls.key_file " + c.tls_key_file.string() +
                " is readable by every user; chmod 0640 (group of the daemon) or 0600");
  }
  return w;
}

int EffectiveWorkers(const DaemonConfig& config) {
  if (config.workers > 0) return config.workers;
  return std::max(1, static_cast<int>(std::thread::hardware_concurrency()));
}

std::string ToToml(const DaemonConfig& c, bool redact_tokens) {
  std::ostringstream out;
  // Keys a flag set say so, so that --print-config shows where a value came from.
  const auto line = [&](const std::string& path, const std::string& value) {
    const std::string key = path.substr(path.find('.') + 1);
    out << key << " = " << value;
    if (const auto it = c.origins.by_key.find(path); it != c.origins.by_key.end()) {
      out << "  # set by " << it->second;
    }
    out << "\n";
  };
  const auto str = [](const std::string& s) { return TomlString(s); };
  const auto num = [](int64_t v) { return std::to_string(v); };
  const auto flag = [](bool b) { return std::string(b ? "true" : "false"); };

  out << "# surfgrindd: the effective configuration"
      << (c.origins.file.empty()
              ? (c.origins.by_key.empty() ? " (built-in defaults)" : " (defaults and flags)")
              : " (from " + c.origins.file + (c.origins.by_key.empty() ? ")" : " and flags)"))
      << ".\n"
      << "# Every key is explained in deploy/surfgrindd.toml."
      << (redact_tokens ? " Token secrets are redacted." : "") << "\n\n";
  out << "[server]\n";
  line("server.listen", str(c.listen));
  line("server.allow_insecure_remote", flag(c.allow_insecure_remote));
  line("server.max_message_mib", num(c.max_message_mib));
  line("server.reflection", flag(c.reflection));
  line("server.shutdown_grace_s", num(c.shutdown_grace_s));
  out << "\n[tls]\n";
  line("tls.cert_file", str(c.tls_cert_file.string()));
  line("tls.key_file", str(c.tls_key_file.string()));
  line("tls.client_ca_file", str(c.tls_client_ca_file.string()));
  out << "\n[auth]\n";
  line("auth.tokens_file", str(c.tokens_file.string()));
  if (!c.file_tokens.empty()) {
    out << "# tokens_file holds " << c.file_tokens.size() << " token(s):";
    for (const TokenEntry& t : c.file_tokens)
      out << " " << t.name << " (" << RoleName(t.role) << ")";
    out << "\n";
  }
  for (const TokenEntry& t : c.tokens) {
    out << "\n[[auth.tokens]]\n"
        << "name = " << str(t.name) << "\n"
        << "role = " << str(RoleName(t.role)) << "\n"
        << "token = " << str(redact_tokens ? std::string(kRedacted) : t.token) << "\n";
  }
  out << "\n[workers]\n";
  line("workers.threads", num(c.workers));
  line("workers.queue_capacity", num(c.queue_capacity));
  line("workers.max_attempts", num(c.max_attempts));
  out << "\n[store]\n";
  line("store.directory", str(c.store_dir.string()));
  line("store.max_finished_jobs", num(c.max_finished_jobs));
  line("store.max_age_days", num(c.max_age_days));
  out << "\n[log]\n";
  line("log.format", str(c.log_format));
  line("log.level", str(c.log_level));
  line("log.file", str(c.log_file.string()));
  out << "\n[metrics]\n";
  line("metrics.listen", str(c.metrics_listen));
  out << "\n[release]\n";
  line("release.link", str(c.release_link));
  line("release.directory", str(c.release_dir.string()));
  out << "\n[limits]\n";
  line("limits.max_program_points", num(c.max_program_points));
  line("limits.max_upload_mib", num(c.max_upload_mib));
  out << "\n[cell_link]\n";
  line("cell_link.kind", str(c.cell_link_kind));
  line("cell_link.local_address", str(c.cell_link_local_address));
  line("cell_link.local_port", num(c.cell_link_local_port));
  line("cell_link.remote_address", str(c.cell_link_remote_address));
  line("cell_link.remote_port", num(c.cell_link_remote_port));
  line("cell_link.channel", str(c.cell_link_channel));
  char hex[16];
  std::snprintf(hex, sizeof hex, "0x%llX", static_cast<unsigned long long>(c.cell_link_base_id));
  line("cell_link.base_id", hex);
  line("cell_link.extended_ids", flag(c.cell_link_extended_ids));
  line("cell_link.max_counter_step", num(c.cell_link_max_counter_step));
  // %.17g: the printed number reads back as the same double, and always as a TOML float.
  const auto real = [](double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.17g", v);
    std::string s = buf;
    if (s.find_first_of(".eEn") == std::string::npos) s += ".0";
    return s;
  };
  line("cell_link.file", str(c.cell_link_file.string()));
  line("cell_link.host", str(c.cell_link_host));
  line("cell_link.port", num(c.cell_link_port));
  line("cell_link.device", str(c.cell_link_device));
  line("cell_link.baud", num(c.cell_link_baud));
  line("cell_link.parity", str(c.cell_link_parity));
  line("cell_link.data_bits", num(c.cell_link_data_bits));
  line("cell_link.stop_bits", num(c.cell_link_stop_bits));
  line("cell_link.rs485", flag(c.cell_link_rs485));
  line("cell_link.unit_id", num(c.cell_link_unit_id));
  line("cell_link.rate_hz", real(c.cell_link_rate_hz));
  line("cell_link.response_timeout_ms", num(c.cell_link_response_timeout_ms));
  line("cell_link.byte_timeout_ms", num(c.cell_link_byte_timeout_ms));
  line("cell_link.reconnect_min_ms", num(c.cell_link_reconnect_min_ms));
  line("cell_link.reconnect_max_ms", num(c.cell_link_reconnect_max_ms));
  line("cell_link.stale_periods", num(c.cell_link_stale_periods));
  line("cell_link.realtime_priority", num(c.cell_link_realtime_priority));
  line("cell_link.pose_frame", str(c.cell_link_pose_frame));
  for (const ModbusBlock& b : c.cell_link_blocks) {
    out << "\n[[cell_link.blocks]]\n"
        << "start_address = " << b.start_address << "\n"
        << "count = " << b.count << "\n"
        << "function = " << str(b.function) << "\n";
    for (const ModbusField& f : b.fields) {
      out << "\n[[cell_link.blocks.fields]]\n"
          << "name = " << str(f.name) << "\n"
          << "offset = " << f.offset << "\n"
          << "type = " << str(f.type) << "\n"
          << "word_order = " << str(f.word_order) << "\n"
          << "scale = " << real(f.scale) << "\n"
          << "unit = " << str(f.unit) << "\n";
    }
  }
  out << "\n[modbus_server]\n";
  line("modbus_server.enabled", flag(c.modbus_server_enabled));
  line("modbus_server.bind_address", str(c.modbus_server_bind_address));
  line("modbus_server.port", num(c.modbus_server_port));
  line("modbus_server.max_clients", num(c.modbus_server_max_clients));
  line("modbus_server.word_order", str(c.modbus_server_word_order));
  line("modbus_server.heartbeat_period_ms", num(c.modbus_server_heartbeat_period_ms));
  line("modbus_server.plc_heartbeat_period_ms", num(c.modbus_server_plc_heartbeat_period_ms));
  line("modbus_server.plc_stale_periods", num(c.modbus_server_plc_stale_periods));
  line("modbus_server.frame_timeout_ms", num(c.modbus_server_frame_timeout_ms));
  line("modbus_server.idle_timeout_ms", num(c.modbus_server_idle_timeout_ms));
  out << "\n[calibration]\n";
  line("calibration.mount", str(c.calibration_mount));
  const auto transform = [&real](const DaemonConfig::Transform& x) {
    std::string s = "[";
    for (size_t i = 0; i < x.size(); ++i) s += (i == 0 ? "" : ", ") + real(x[i]);
    return s + "]";
  };
  line("calibration.x_tw", transform(c.calibration_x_tw));
  line("calibration.x_bc", transform(c.calibration_x_bc));
  line("calibration.x_bw", transform(c.calibration_x_bw));
  line("calibration.x_tc", transform(c.calibration_x_tc));
  return out.str();
}

}  // namespace surfgrind::config
