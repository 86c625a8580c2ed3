// A program's --config file (TOML, read by CLI11) checked for keys that name no option.
// CLI11 ignores such keys (its error mode would say only "INI was not able to parse lisen"), so a
// typo silently left that option at its default. revisitd and revisit-ros2 call this after
// parsing. The program links CLI11 (header only); this file needs only its declaration.
#pragma once

#include <string>

namespace CLI {
class App;
}

namespace revisit {

// Reads the --config file of `app` again (when one was given) and refuses every key that is not
// an option's long name (or the one-letter short name of an option, as CLI11 reads it), naming
// the nearest one. Returns false, after writing
// "<program>: config file F: unknown key 'K'; did you mean 'X'?" lines to stderr, when some key
// is unknown or the file cannot be read.
bool CheckConfigKeys(CLI::App& app, const std::string& program);

}  // namespace revisit
