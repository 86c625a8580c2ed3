// revisit stats | token new
#include <cstdio>

#include "client/cli/cli.h"
#include "common/sha256.h"

namespace revisit::cli {

namespace {

class Stats : public Command {
 public:
  explicit Stats(CLI::App& app) : sub_(app.add_subcommand("stats", "print the server's counters (JSON)")) {}
  bool Parsed() const override { return sub_->parsed(); }
  int Run(Client* c) override {
    std::printf("%s\n", c->Stats().dump(2).c_str());
    return 0;
  }

 private:
  CLI::App* sub_;
};

class TokenNew : public Command {
 public:
  explicit TokenNew(CLI::App* token)
      : sub_(token->add_subcommand("new",
                                   "print a fresh random token (256 bits) and the [[token]] entry to add to the "
                                   "server's auth file (which keeps only its SHA-256); connects to nothing")) {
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
    std::printf(
        "token: %s\n\n# add to the server's auth file, then reload it (kill -HUP):\n[[token]]\nname = %s\n"
        "sha256 = \"%s\"\nrole = \"%s\"\nmaps = %s\n",
        t.c_str(), nlohmann::json(name_).dump().c_str(), Sha256Hex(t).c_str(), role_.c_str(), maps.dump().c_str());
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
