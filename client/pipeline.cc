// A Client's pipeline: up to a window of requests in flight, resends of refused ("overloaded")
// requests with backoff, and failover with the requests a dropped connection left unanswered.
#include <map>
#include <set>
#include <thread>

#include "client/client_impl.h"
#include "client/replies.h"

namespace revisit::client {

using proto::MessageType;

namespace {
bool IsShuttingDown(const proto::Frame& f) { return IsError(f) && ErrorOf(f).first == proto::errc::kShuttingDown; }
}  // namespace

void Connection::Pipeline(size_t count, int window, const std::function<uint32_t(size_t)>& send,
                            const std::function<void(size_t, const proto::Frame&)>& answer,
                            const std::function<bool(size_t)>& resendable) {
  std::map<uint32_t, size_t> pending;
  std::map<size_t, int> attempts;                     // item -> resends so far
  std::multimap<Clock::time_point, size_t> retry_at;  // items to resend, by when
  std::set<size_t> resend;                            // items to send again at once (failover)
  size_t sent = 0;
  bool draining = false;  // the server answered shutting_down: nothing more is sent to it
  int drops = 0;          // failovers since the last answer
  Arm();
  ReplaceIfClosed(&drops);
  while (sent < count || !pending.empty() || !retry_at.empty() || !resend.empty()) {
    try {
      if (draining && pending.empty()) {  // the old server answered all it had: move on
        draining = false;
        Failover(&drops);
        Arm();
      }
      while (!draining && static_cast<int>(pending.size()) < std::max(1, window)) {
        size_t i;
        if (!resend.empty()) {
          i = *resend.begin();
          resend.erase(resend.begin());
        } else if (!retry_at.empty() && retry_at.begin()->first <= Clock::now()) {
          i = retry_at.begin()->second;
          retry_at.erase(retry_at.begin());
        } else if (sent < count) {
          i = sent++;
        } else {
          break;
        }
        try {
          pending[send(i)] = i;
        } catch (const ClientError& e) {
          if (e.code() == kConnectionLost) resend.insert(i);  // not sent whole
          throw;
        }
      }
      if (pending.empty()) {  // only resends are left, none due yet
        if (!draining && resend.empty()) std::this_thread::sleep_until(retry_at.begin()->first);
        Arm();  // no reply was awaited meanwhile
        continue;
      }
      proto::Frame f = Receive();
      auto it = pending.find(f.request_id);
      if (it == pending.end()) {
        if (IsError(f)) {
          auto [code, message] = ErrorOf(f);
          throw ClientError(code, message);
        }
        continue;  // stale answer
      }
      const size_t i = it->second;
      pending.erase(it);
      Arm();  // the next reply awaited has a deadline of its own
      // The server is stopping and did nothing with this request: a replica takes it, and the
      // rest, once this server has answered what it is still working on.
      if (failover() && IsShuttingDown(f)) {
        resend.insert(i);
        draining = true;
        continue;
      }
      drops = 0;
      // A full server queue refused the request before doing anything: resend it later
      // (5 ms, 10 ms, ... up to 640 ms apart) instead of reporting a failure.
      if (IsError(f) && ErrorOf(f).first == "overloaded" && attempts[i] < overload_retries) {
        const int n = attempts[i]++;
        // Jitter (50-100% of the step) so that requests refused together do not return together.
        const double step = 5 << std::min(n, 7);
        const double ms = step * std::uniform_real_distribution<double>(0.5, 1.0)(jitter);
        retry_at.emplace(Clock::now() + std::chrono::microseconds(static_cast<int64_t>(ms * 1000)), i);
        continue;
      }
      answer(i, f);
    } catch (const ClientError& e) {
      if (!failover() || e.code() != kConnectionLost) throw;
      // The connection dropped with `pending` unanswered: those safe to repeat go to the next
      // server, the others are reported as failed (they may or may not have been done).
      const std::string where = Where();
      std::set<size_t> lost;
      for (const auto& [id, i] : pending) lost.insert(i);
      pending.clear();
      draining = false;
      Failover(&drops);
      Arm();
      for (size_t i : lost) {
        if (resendable(i)) {
          resend.insert(i);
        } else {
          answer(i, proto::MakeError(0, kConnectionFailed,
                                     where + " dropped the connection before answering; not resent, as it may "
                                             "have been done (an upload without a seq)"));
        }
      }
    }
  }
}

}  // namespace revisit::client
