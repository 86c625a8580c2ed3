#include "common/config_keys.h"

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <vector>

#include <CLI/CLI.hpp>

#include "common/edit_distance.h"

namespace revisit {

bool CheckConfigKeys(CLI::App& app, const std::string& program) {
  CLI::Option* config = app.get_config_ptr();
  if (config == nullptr || config->count() == 0) return true;
  const std::string path = config->as<std::string>();
  std::vector<std::string> names;
  for (const CLI::Option* opt : app.get_options()) {
    if (opt == config || !opt->get_configurable()) continue;
    for (const std::string& name : opt->get_lnames()) names.push_back(name);
    for (const std::string& name : opt->get_snames()) names.push_back(name);  // CLI11 reads "k = 5" as -k
  }
  std::vector<CLI::ConfigItem> items;
  try {
    items = app.get_config_formatter()->from_file(path);
  } catch (const CLI::Error& e) {
    std::fprintf(stderr, "%s: cannot read config file %s: %s\n", program.c_str(), path.c_str(), e.what());
    return false;
  }
  bool ok = true;
  for (const CLI::ConfigItem& item : items) {
    if (item.name == "++" || item.name == "--") continue;  // CLI11's section open/close markers
    const std::string key = item.fullname();
    if (item.parents.empty() && std::find(names.begin(), names.end(), item.name) != names.end()) continue;
    std::string best;
    size_t best_distance = SIZE_MAX;
    for (const std::string& name : names) {
      size_t distance = EditDistance(item.name, name);
      if (distance < best_distance) best_distance = distance, best = name;
    }
    std::string hint = "; " + program + " --help lists the options (keys are their long names without dashes)";
    if (best_distance <= std::max<size_t>(2, item.name.size() / 3))
      hint = "; did you mean '" + best + "'?";
    std::fprintf(stderr, "%s: config file %s: unknown key '%s'%s\n", program.c_str(), path.c_str(), key.c_str(),
                 hint.c_str());
    ok = false;
  }
  return ok;
}

}  // namespace revisit
