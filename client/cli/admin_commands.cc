// revisit stats | token new
#include <cstdio>

#include "client/cli/cli.h"
#include "common/sha256.h"
#include "proto/reply_json.h"

namespace revisit::cli {

namespace {

class Stats : public Command {
 public:
  explicit Stats(CLI::App& app)
      : sub_(app.add_subcommand("stats",
                                "print the server's counters: requests and errors by name, connections, memory, "
                                "inference")) {
    sub_->add_flag("--json", json_, "print JSON (stats' fields, as PROTOCOL.md lists them)");
  }
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    const client::ServerStats s = c->Stats();
    if (json_) {
      std::printf("%s\n", proto::ToJson(s).dump(2).c_str());
      return 0;
    }
    const auto& i = s.inference;
    std::printf("%-12s %.1f s\n", "uptime", s.uptime_s);
    std::printf("%-12s %lld, model %s\n", "maps", static_cast<long long>(s.maps), Printable(s.model_identity).c_str());
    std::printf("%-12s %lld open, %lld since start\n", "connections", static_cast<long long>(s.connections.open),
                static_cast<long long>(s.connections.total));
    std::printf("%-12s %lld requests in flight, %s of requests buffered, %s of replies queued\n", "now",
                static_cast<long long>(s.inflight), HumanBytes(s.buffered_request_bytes).c_str(),
                HumanBytes(s.queued_reply_bytes).c_str());
    if (s.rss_bytes) std::printf("%-12s %s resident\n", "memory", HumanBytes(*s.rss_bytes).c_str());
    std::printf(
        "%-12s %s, %d workers, batches of at most %d: %lld images in %lld batches (mean %.2f), "
        "%lld queued, %lld refused as overloaded, %lld failed\n",
        "inference", Printable(i.engine).c_str(), i.workers, i.max_batch, static_cast<long long>(i.images),
        static_cast<long long>(i.batches), i.mean_batch, static_cast<long long>(i.queued),
        static_cast<long long>(i.rejected_overloaded), static_cast<long long>(i.failures));
    for (const auto* counts : {&s.requests, &s.errors}) {
      std::printf("\n%-24s %12s\n", counts == &s.requests ? "requests" : "errors", "count");
      if (counts->empty()) std::printf("(none)\n");
      for (const auto& [name, n] : *counts)
        std::printf("%-24s %12llu\n", Printable(name).c_str(), static_cast<unsigned long long>(n));
    }
    return 0;
  }

 private:
  CLI::App* sub_;
  bool json_ = false;
};

class TokenNew : public Command {
 public:
  explicit TokenNew(CLI::App* token)
      : sub_(token->add_subcommand(
            "new",
            "make a fresh random token (256 bits): the token alone on stdout (so that `revisit token new ... > FILE` "
            "saves a file for --token-file), and on stderr the [[token]] entry to add to the server's auth file "
            "(which keeps only its SHA-256); connects to nothing")) {
    sub_->add_option("--name", name_, "who holds it (shown in the server's logs)")->required();
    sub_->add_option("--role", role_, "read (query), write (also upload, delete places) or admin (everything)")
        ->capture_default_str()
        ->check(CLI::IsMember({"read", "write", "admin"}));
    sub_->add_option("--map", maps_, "a map it may use (repeatable), or '*' for every map")->required();
  }
  bool Parsed() const override { return sub_->parsed(); }
  bool NeedsServer() const override { return false; }
  int Run(Client*) override {
    const std::string t = NewToken();
    const nlohmann::json maps = maps_;
    std::printf("%s\n", t.c_str());
    std::fflush(stdout);
    std::fprintf(stderr,
                 "# add to the server's auth file, then reload it (kill -HUP):\n[[token]]\nname = %s\n"
                 "sha256 = \"%s\"\nrole = \"%s\"\nmaps = %s\n",
                 nlohmann::json(name_).dump().c_str(), Sha256Hex(t).c_str(), role_.c_str(), maps.dump().c_str());
    return 0;
  }

 private:
  CLI::App* sub_;
  std::string name_, role_ = "read";
  std::vector<std::string> maps_;
};

}  // namespace

std::vector<std::unique_ptr<Command>> MakeAdminCommands(CLI::App& app) {
  std::vector<std::unique_ptr<Command>> out;
  out.push_back(std::make_unique<Stats>(app));
  auto* token = app.add_subcommand("token", "make tokens for a revisitd started with --auth-file");
  token->require_subcommand(1);
  out.push_back(std::make_unique<TokenNew>(token));
  return out;
}

}  // namespace revisit::cli
