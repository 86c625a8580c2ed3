// revisit: command-line client of revisitd. The options every subcommand shares are here; each
// subcommand is in its own file (client/cli/*_commands.cc).
#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <string_view>

#include <CLI/CLI.hpp>

#include "client/cli/cli.h"
#include "common/version.h"
#include "proto/messages.h"

using revisit::cli::Client;
using revisit::cli::ClientError;
using revisit::cli::Printable;

namespace {

// The exit statuses, for --help's footer (README.md "Exit status" lists the same).
constexpr const char* kExitStatusFooter =
    "Exit status: 0 success; 1 an error (the server's or a file's, named on stderr); 2 a usage error "
    "(unknown subcommand or option, a missing or invalid argument); 3 an upload that stored some files "
    "but not all (each failure listed at the end).";

// A word the parser did not take, found by walking argv as CLI11 would: an option that no
// subcommand on the path (nor the app) has, or a word where a subcommand belongs that names none.
// Returns "" when every word is known (then CLI11's own message says what is wrong).
std::string UnknownWord(CLI::App& app, int argc, char** argv) {
  CLI::App* at = &app;
  auto path = [&] {  // "revisit map " for the map subcommands
    std::string p;
    for (CLI::App* a = at; a != &app; a = a->get_parent()) p = a->get_name() + " " + p;
    return "revisit " + p;
  };
  auto find_option = [&](const std::string& name) -> CLI::Option* {
    for (CLI::App* a = at; a; a = a->get_parent())
      if (auto* o = a->get_option_no_throw(name)) return o;
    return nullptr;
  };
  for (int i = 1; i < argc; ++i) {
    const std::string word = argv[i];
    if (word == "--") break;
    if (word.size() > 1 && word[0] == '-' && !(word[1] >= '0' && word[1] <= '9') && word[1] != '.') {
      const bool lng = word.rfind("--", 0) == 0;
      std::string name = word.substr(0, word.find('='));
      if (!lng) name = name.substr(0, 2);  // -k5, -k 5
      if (name == "--help" || name == "-h") continue;
      CLI::Option* o = find_option(name);
      if (!o) {
        std::vector<std::string> known{"--help"};
        for (CLI::App* a = at; a; a = a->get_parent())
          for (const CLI::Option* opt : a->get_options())
            for (const auto& l : opt->get_lnames()) known.push_back("--" + l);
        return "unknown option '" + word.substr(0, word.find('=')) + "'" +
               revisit::cli::DidYouMean(name, known) + " (" + path() +
               "--help lists the options)";
      }
      // Its values: at least one for an option that takes them (vectors may take more, but a
      // word after them cannot be told from a positional without the whole parse).
      const bool inline_value = word.find('=') != std::string::npos || (!lng && word.size() > 2);
      if (o->get_type_size_max() > 0 && !inline_value) i += std::max(1, o->get_expected_min());
      continue;
    }
    // A positional word: a subcommand name where the app at hand takes one and no positionals.
    auto subs = at->get_subcommands([](CLI::App*) { return true; });
    if (subs.empty() || !at->get_options([](const CLI::Option* o) { return o->get_positional(); }).empty()) continue;
    CLI::App* next = nullptr;
    std::vector<std::string> names;
    for (CLI::App* s : subs) {
      names.push_back(s->get_name());
      if (s->check_name(word)) next = s;
    }
    if (!next)
      return "unknown subcommand '" + word + "'" + revisit::cli::DidYouMean(word, names) + " (" + path() +
             "--help lists them)";
    at = next;
  }
  return "";
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "revisit: client for the Revisit place-map server (revisitd). Create maps, upload reference "
      "traversals, query with images for ranked revisit candidates."};
  app.require_subcommand(1);
  app.footer(kExitStatusFooter);
  const char* env = std::getenv("REVISIT_SERVER");
  const std::string default_server = "127.0.0.1:" + std::to_string(revisit::proto::kDefaultPort);
  std::string server = env && *env ? env : default_server;
  app.set_version_flag("--version", REVISIT_VERSION);
  app.add_option("--server", server,
                 "revisitd address HOST:PORT, or replicas as a comma-separated list (a:7878,b:7878,[::1]:7878): "
                 "tried in order, the next one taking over a refused or dropped connection "
                 "(default: $REVISIT_SERVER, same form, else " +
                     default_server + ")")
      ->capture_default_str();
  int overload_retries = 8;
  app.add_option("--overload-retries", overload_retries,
                 "resend an upload or query the server refused as overloaded up to N times, with backoff (0 = never)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);

  revisit::client::ClientOptions client_options;
  app.add_option("--timeout", client_options.timeout_s,
                 "deadline of each request, seconds (at most " +
                     std::to_string(static_cast<int>(revisit::client::kMaxCallTimeoutS)) +
                     "): sending it and receiving its whole answer "
                     "(uploads and queries of several files: each answer awaited). Past it the request fails with "
                     "'timeout', is not resent, and the connection is closed")
      ->capture_default_str()
      ->check(CLI::Range(0.001, revisit::client::kMaxCallTimeoutS));

  revisit::client::TlsOptions tls;
  app.add_flag("--tls", tls.enabled, "connect with TLS (a revisitd started with --tls-cert/--tls-key)");
  app.add_option("--tls-ca", tls.ca_file,
                 "PEM file of the CA(s) to verify the server's certificate with "
                 "(implies --tls; default: the system's trusted CAs)")
      ->check(CLI::ExistingFile);
  app.add_option("--tls-name", tls.server_name,
                 "name the server's certificate must carry (default: each --server host)");

  std::vector<std::unique_ptr<revisit::cli::Command>> commands;
  for (auto* make : {revisit::cli::MakeMapCommands, revisit::cli::MakePlaceCommands, revisit::cli::MakeQueryCommands,
                     revisit::cli::MakeAdminCommands})
    for (auto& c : make(app)) commands.push_back(std::move(c));

  std::string token, token_file;
  if (const char* t = std::getenv("REVISIT_TOKEN")) token = t;
  app.add_option("--token", token, "token for a server with --auth-file (default: $REVISIT_TOKEN)");
  app.add_option("--token-file", token_file,
                 "read the token from this file: the token alone (what `revisit token new > FILE` saves; "
                 "surrounding whitespace ignored), or a first line 'token: TOKEN' as earlier releases printed it")
      ->check(CLI::ExistingFile);

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // --help and --version end here too, with status 0; every usage error exits 2.
    if (e.get_exit_code() == 0) return app.exit(e);
    const std::string unknown = UnknownWord(app, argc, argv);
    if (unknown.empty()) {
      app.exit(e);
    } else {
      std::fprintf(stderr, "error: %s\n", unknown.c_str());
    }
    return 2;
  }

  try {
    for (auto& command : commands) {
      if (!command->Parsed()) continue;
      if (!command->NeedsServer()) return command->Run(nullptr);
      if (!token_file.empty()) token = revisit::client::ReadTokenFile(token_file);
      auto servers = revisit::client::ParseServerList(server);
      if (!tls.ca_file.empty() || !tls.server_name.empty()) tls.enabled = true;
      Client c(std::move(servers), tls, token, client_options);
      c.SetOverloadRetries(overload_retries);
      return command->Run(&c);
    }
  } catch (const ClientError& e) {
    std::fprintf(stderr, "error: %s: %s\n", Printable(e.code()).c_str(), Printable(e.what()).c_str());
    const std::string hint = revisit::cli::ErrorHint(e.code(), !token.empty());
    if (!hint.empty()) std::fprintf(stderr, "%s\n", hint.c_str());
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
  return 0;
}
