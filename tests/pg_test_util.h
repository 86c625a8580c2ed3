// PostgreSQL for tests: a fresh database per test on the cluster named by REVISIT_TEST_POSTGRES
// (deploy/pg.sh run sets it; deploy/test.sh runs every test that way). Without it the
// PostgreSQL tests skip, unless REVISIT_REQUIRE_POSTGRES=1 (deploy/test.sh), when they fail.
#pragma once

#include <libpq-fe.h>
#include <unistd.h>

#include <atomic>
#include <cstdlib>
#include <string>

#include <gtest/gtest.h>

namespace revisit::testing {

// The cluster's URI, or "" when there is none.
inline std::string PostgresClusterUri() {
  const char* uri = std::getenv("REVISIT_TEST_POSTGRES");
  return uri ? uri : "";
}

inline bool PostgresRequired() {
  const char* r = std::getenv("REVISIT_REQUIRE_POSTGRES");
  return r && std::string(r) == "1";
}

// Runs one statement on `uri` (outside any transaction); "" when it succeeded, else the error.
inline std::string PgExec(const std::string& uri, const std::string& sql) {
  PGconn* c = PQconnectdb(uri.c_str());
  std::string error;
  if (PQstatus(c) != CONNECTION_OK) {
    error = PQerrorMessage(c);
  } else {
    PGresult* r = PQexec(c, sql.c_str());
    if (PQresultStatus(r) != PGRES_COMMAND_OK && PQresultStatus(r) != PGRES_TUPLES_OK) error = PQresultErrorMessage(r);
    PQclear(r);
  }
  PQfinish(c);
  return error;
}

// `uri` with its database name replaced.
inline std::string WithDatabase(const std::string& uri, const std::string& name) {
  const size_t scheme = uri.find("://");
  const size_t slash = uri.find('/', scheme == std::string::npos ? 0 : scheme + 3);
  const size_t query = uri.find('?');
  const std::string base = slash == std::string::npos ? uri.substr(0, query) : uri.substr(0, slash);
  return base + "/" + name + (query == std::string::npos ? "" : uri.substr(query));
}

// A database of its own on the test cluster, dropped at the end.
class PgScratchDatabase {
 public:
  PgScratchDatabase() {
    admin_ = PostgresClusterUri();
    if (admin_.empty()) return;
    static std::atomic<int> counter{0};
    name_ = "revisit_test_" + std::to_string(::getpid()) + "_" + std::to_string(counter++);
    const std::string error = PgExec(admin_, "CREATE DATABASE " + name_);
    EXPECT_EQ(error, "");
    if (error.empty()) uri_ = WithDatabase(admin_, name_);
  }
  ~PgScratchDatabase() {
    if (!uri_.empty()) PgExec(admin_, "DROP DATABASE IF EXISTS " + name_ + " WITH (FORCE)");
  }
  PgScratchDatabase(const PgScratchDatabase&) = delete;
  PgScratchDatabase& operator=(const PgScratchDatabase&) = delete;
  const std::string& uri() const { return uri_; }  // "" without a cluster

 private:
  std::string admin_, name_, uri_;
};

// In a test body: skips (or fails, when required) without a cluster.
#define REVISIT_NEED_POSTGRES()                                                                 \
  do {                                                                                          \
    if (::revisit::testing::PostgresClusterUri().empty()) {                                     \
      if (::revisit::testing::PostgresRequired()) FAIL() << "REVISIT_TEST_POSTGRES is not set"; \
      GTEST_SKIP() << "no PostgreSQL cluster (run under deploy/pg.sh run -- ...)";              \
    }                                                                                           \
  } while (0)

}  // namespace revisit::testing
