// Compiled (syntax only) by the status_is_nodiscard test, which expects the compiler to reject
// it: a Status returned and dropped is an "ignoring return value" error under
// -Werror=unused-result (common/status.h declares Status [[nodiscard]]).
#include "common/status.h"

namespace {
revisit::Status Write() { return revisit::Status::Error(revisit::StatusCode::kStorageError, "disk full"); }
}  // namespace

int main() {
  Write();  // dropped: must not compile
  return 0;
}
