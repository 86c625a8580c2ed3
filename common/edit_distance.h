// Edit distance for "did you mean" suggestions (the CLI's subcommands and options, revisitd's
// config keys).
#pragma once

#include <cstddef>
#include <string>

namespace revisit {

// Insertions, deletions, substitutions and swaps of two neighbours (qurey, query) each cost 1.
size_t EditDistance(const std::string& a, const std::string& b);

}  // namespace revisit
