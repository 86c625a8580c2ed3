// revisit: command-line client of revisitd. The options every subcommand shares are here; each
// subcommand is in its own file (client/cli/*_commands.cc).
#include <cstdio>
#include <cstdlib>
#include <sstream>

#include <CLI/CLI.hpp>

#include "client/cli/cli.h"
#include "common/version.h"
#include "proto/messages.h"

using revisit::cli::Client;
using revisit::cli::ClientError;
using revisit::cli::Printable;

int main(int argc, char** argv) {
  CLI::App app{
      "revisit: client for the Revisit place-map server (revisitd). Create maps, upload reference "
      "traversals, query with images for ranked revisit candidates."};
  app.require_subcommand(1);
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
                 "deadline of each request, seconds (at most 60): sending it and receiving its whole answer "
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
  app.add_option("--token-file", token_file, "read the token from this file (first line)")->check(CLI::ExistingFile);

  CLI11_PARSE(app, argc, argv);

  try {
    for (auto& command : commands) {
      if (!command->Parsed()) continue;
      if (!command->NeedsServer()) return command->Run(nullptr);
      if (!token_file.empty()) {
        std::istringstream lines(revisit::cli::ReadFile(token_file));
        std::getline(lines, token);
        while (!token.empty() && (token.back() == '\r' || token.back() == ' ')) token.pop_back();
      }
      auto servers = revisit::client::ParseServerList(server);
      if (!tls.ca_file.empty() || !tls.server_name.empty()) tls.enabled = true;
      Client c(std::move(servers), tls, token, client_options);
      c.SetOverloadRetries(overload_retries);
      return command->Run(&c);
    }
  } catch (const ClientError& e) {
    std::fprintf(stderr, "error: %s: %s\n", Printable(e.code()).c_str(), Printable(e.what()).c_str());
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
  return 0;
}
