// Typed replies: every successful answer's JSON header, one struct per message, as the server
// builds it and the clients read it. proto/reply_json.h turns each into JSON and back (strictly);
// this header has no JSON in it, so that the client library's public header can include it.
// Every field is documented in proto/PROTOCOL.md. Fields that an older server (of the same
// protocol) did not send have a default that says "none" and are noted "older servers: ...".
#pragma once

#include <cstdint>
#include <map>
#include <optional>
#include <string>
#include <vector>

namespace revisit::proto {

// ---- hello ----

// The model a server runs.
struct ModelInfo {
  std::string identity;                   // hex SHA-256 of the model file and its preprocessing/output fields
  std::string architecture;               // its sidecar's architecture name
  int dim = 0;                            // floats per descriptor
  int input_width = 0, input_height = 0;  // pixels of the image the model reads
};

struct HelloReply {
  std::string server;           // "revisitd"
  std::string server_version;   // its release, e.g. "1.0.0"
  int protocol = 0;             // wire protocol it speaks
  std::string auth;             // "none" (no auth file) or "token"
  int64_t max_frame_bytes = 0;  // largest request frame it takes, bytes (header and body)
  ModelInfo model;
};

// ---- maps ----

struct CreateMapReply {  // {"map", "created": true}
  std::string map;
};

struct DeleteMapReply {  // {"map", "deleted": true}
  std::string map;
};

struct RedescribeMapReply {  // {"map", "started": true, "total"}
  std::string map;
  int64_t total = 0;  // images to describe
};

// One map as list_maps reports it (a token with rights to some maps sees only those).
struct MapListing {
  std::string name;
  int64_t places = 0, traversals = 0;
  bool model_compatible = true;  // made by the server's model; otherwise it refuses queries and uploads
};

struct ListMapsReply {
  std::vector<MapListing> maps;  // in name order
};

// One traversal of a map.
struct TraversalInfo {
  std::string name;
  int64_t places = 0;                   // places stored in it
  int64_t first_seq = 0, last_seq = 0;  // its lowest and highest seq
};

// The model that made a map's descriptors.
struct MapModel {
  std::string identity;     // that model's identity (as ModelInfo::identity)
  int dim = 0;              // floats per descriptor
  bool compatible = false;  // the server runs that model; otherwise it refuses queries and uploads
};

// The images a map keeps (create_map's keep_images). Older servers: none.
struct KeptImages {
  bool kept = false;  // the map stores every upload's image
  int64_t count = 0;  // images stored
  int64_t bytes = 0;  // their total size, bytes
};

// A map's re-describe (redescribe_map).
struct RedescribeProgress {
  // "never", "running", "done", "failed: <why> (nothing was changed)" or "stopped: ..."
  std::string state;
  int64_t done = 0, total = 0;  // images described so far, of the total
};

// The second-stage vectors a map holds in memory (re-ranking). Older servers: none.
struct RerankInfo {
  int64_t places = 0;       // places whose vector is in memory (0 with the server's --no-rerank)
  int dim = 0;              // values per vector; 0 when the model has no second stage
  int bytes_per_place = 0;  // stored bytes per place (dim + scale and tag), 0 without a second stage
};

// A map's search index.
struct IndexInfo {
  std::string type;    // "flann_kdtree_forest"
  int trees = 0;       // trees in the forest
  int checks = 0;      // leaves searched per query; -1 = exact search
  int64_t points = 0;  // descriptors in the index
  // "empty", "built from uploads", "loaded" (from its saved form), "rebuilt (<why>)" or "not loaded: model mismatch"
  std::string state;
  bool unsaved_changes = false;  // changed since it was last saved
};

struct MapInfoReply {
  std::string name;
  int64_t places = 0;
  double created_at = 0;  // Unix seconds
  std::vector<TraversalInfo> traversals;
  MapModel model;
  KeptImages images;
  std::optional<RedescribeProgress> redescribe;  // older servers: none
  RerankInfo rerank;
  IndexInfo index;
};

// ---- stats ----

// The server's inference pool.
struct InferenceStats {
  int64_t images = 0;               // images described since start
  int64_t batches = 0;              // forward passes since start
  double mean_batch = 0;            // images per forward pass (0 before the first)
  int64_t queued = 0;               // images waiting now
  int64_t rejected_overloaded = 0;  // images refused as overloaded (the queue was full)
  int64_t failures = 0;             // images whose forward pass failed
  int workers = 0;                  // inference threads
  std::string engine;               // "xnnpack" or "opencv"
  int max_batch = 0;                // images per forward pass at most
};

// The server's counters, each since it started unless it says "now".
struct StatsReply {
  std::map<std::string, uint64_t> requests;  // requests received, by message name ("query", ...)
  std::map<std::string, uint64_t> errors;    // error replies (and framing errors), by error code
  double uptime_s = 0;                       // seconds since start
  struct Connections {
    int64_t open = 0;   // connections now
    int64_t total = 0;  // connections accepted since start
  } connections;
  int64_t inflight = 0;                // requests being worked on now (not counting this one)
  int64_t buffered_request_bytes = 0;  // bytes of requests received and not yet answered, now
  int64_t queued_reply_bytes = 0;      // bytes of replies waiting to be sent, now
  std::optional<int64_t> rss_bytes;    // resident memory of the process, bytes (where /proc tells it)
  InferenceStats inference;
  int64_t maps = 0;            // maps it serves (a token: the maps it may see)
  std::string model_identity;  // "model": the identity of the model it runs (as ModelInfo::identity)
};

// ---- places ----

// A stored place, as upload, query and query_sequence replies show it.
struct Place {
  int64_t place_id = 0;
  std::string traversal;
  int64_t seq = 0;   // position in its traversal
  std::string name;  // the uploaded image's file name
  // The upload's meta (pose, GPS, anything): a JSON object, as compact JSON text.
  std::string meta = "{}";
  std::optional<double> timestamp;  // Unix seconds, where the upload gave one
};

struct UploadReply {  // the place's fields and "duplicate", in one object
  Place place;
  // The traversal already held this seq with the same image bytes (a retry): nothing new was
  // stored and the place is the one stored before.
  bool duplicate = false;
};

struct DeletePlacesReply {
  std::string map, traversal;
  int64_t deleted = 0;  // places deleted
};

// ---- queries ----

// The answer's confidence in its best candidate: the calibrated probability that it is a true
// revisit, and whether that reaches the model's acceptance threshold. Sent ("confidence",
// "accept") only where the model's sidecar is calibrated for the answer.
struct Confidence {
  float probability = 0;
  bool accept = false;
};

struct QueryCandidate {  // the place's fields, "distance" and "score", in one object
  Place place;
  float distance = 0;  // Euclidean descriptor distance: smaller is more similar
  // What ranked it (lower is better): re-ranked, the fused score of the two stages; otherwise
  // the distance. Older servers: the distance.
  float score = 0;
};

struct QueryReply {
  std::string map;
  bool reranked = false;  // the shortlist was re-ranked with the second stage (older servers: false)
  std::vector<QueryCandidate> candidates;  // best first
  std::optional<Confidence> confidence;
};

struct DescribeReply {  // and a body of `dim` float32 values
  int dim = 0;
};

struct SequenceCandidate {  // the place's fields and the four below, in one object
  Place place;
  float distance = 0;        // the newest frame's descriptor distance to it
  float sequence_score = 0;  // mean z-scored distance along the best path ending here (lower is better)
  float velocity = 0;        // that path's velocity, places per frame
  int frames_matched = 0;    // frames of the window that found a place on that path
};

// How one frame lies in a query_sequence reply's body: "descriptor" (second_stage_bytes 0) or
// "described" (a descriptor, then second_stage_bytes of its second stage).
struct ReturnedFrame {
  int64_t bytes = 0;  // 4 x dim, + second_stage_bytes
  int64_t second_stage_bytes = 0;
};

struct QuerySequenceReply {  // and a body of the frames as `returned` lays them out
  std::string map;
  int64_t frames = 0;  // frames of the request
  int dim = 0;         // floats per descriptor
  double min_velocity = 0, max_velocity = 0;  // "velocity": [min, max], as used
  int fused_frames = 0;                       // frames scored over both stages (older servers: 0)
  std::vector<SequenceCandidate> candidates;  // for the newest frame, best first
  // One entry per frame, oldest first. Older servers: empty, and the body is one descriptor per frame.
  std::vector<ReturnedFrame> returned;
  std::optional<Confidence> confidence;
};

// ---- errors ----

// An error frame's header (proto/messages.h's Error, as a reply): a stable code, and a message for people.
struct ErrorReply {
  std::string code, message;
};

}  // namespace revisit::proto
