#include "eval/report.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <stdexcept>

#include <fmt/format.h>
#include <openssl/evp.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace revisit::eval {

namespace fs = std::filesystem;

namespace {

constexpr int kMaxD = 20;

nlohmann::json Num(double v) { return std::isnan(v) || v < 0 ? nlohmann::json(nullptr) : nlohmann::json(v); }

// A label made safe for a file name.
std::string Slug(const std::string& label) {
  std::string s;
  for (char c : label) s += std::isalnum(static_cast<unsigned char>(c)) || c == '-' ? c : '_';
  return s.empty() ? "method" : s;
}

std::string HtmlEscape(const std::string& s) {
  std::string o;
  for (char c : s) {
    switch (c) {
      case '&': o += "&amp;"; break;
      case '<': o += "&lt;"; break;
      case '>': o += "&gt;"; break;
      case '"': o += "&quot;"; break;
      default: o += c;
    }
  }
  return o;
}

// gnuplot string literal in single quotes (a quote is doubled).
std::string GpQuote(const std::string& s) {
  std::string o = "'";
  for (char c : s) o += c == '\'' ? std::string("''") : std::string(1, c);
  return o + "'";
}

std::string Base64File(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(in)), {});
  std::string out(4 * ((bytes.size() + 2) / 3) + 1, '\0');
  const int n = EVP_EncodeBlock(reinterpret_cast<unsigned char*>(out.data()),
                                reinterpret_cast<const unsigned char*>(bytes.data()), static_cast<int>(bytes.size()));
  out.resize(static_cast<size_t>(n));
  return out;
}

void WriteFile(const std::string& path, const std::string& text) {
  std::ofstream out(path, std::ios::binary);
  out << text;
  if (!out) throw std::runtime_error("cannot write " + path);
}

bool IsCorrect(const GroundTruth& gt, size_t q, int ref) {
  const auto& p = gt.positives[q];
  return std::binary_search(p.begin(), p.end(), ref);
}

// Block-averaged (or block-max) matrix of at most side x side cells, written as gnuplot
// "matrix" text: one line per reference block, one column per query block.
void WriteMatrix(const std::string& path, const std::vector<float>& m, size_t nr, size_t nq, size_t side,
                 bool use_max) {
  const size_t br = (nr + side - 1) / side, bq = (nq + side - 1) / side;
  std::ostringstream os;
  for (size_t r0 = 0; r0 < nr; r0 += br) {
    for (size_t q0 = 0; q0 < nq; q0 += bq) {
      double acc = use_max ? -std::numeric_limits<double>::infinity() : 0;
      size_t n = 0;
      for (size_t r = r0; r < std::min(nr, r0 + br); ++r)
        for (size_t q = q0; q < std::min(nq, q0 + bq); ++q, ++n) {
          const double v = m[r * nq + q];
          acc = use_max ? std::max(acc, v) : acc + v;
        }
      os << (q0 ? " " : "") << (use_max ? acc : acc / static_cast<double>(n));
    }
    os << "\n";
  }
  WriteFile(path, os.str());
}

struct Plotter {
  std::string dir;
  bool ok = true;
  std::string error;
  std::vector<std::string> written;

  // Runs a gnuplot script; records the PNG on success.
  bool Run(const std::string& name, const std::string& script) {
    const std::string gp = dir + "/data/" + name + ".gp";
    WriteFile(gp, "set terminal pngcairo size 800,600 font 'sans,16' noenhanced\nset output " +
                      GpQuote(dir + "/" + name + ".png") + "\n" + script);
    const std::string cmd = "gnuplot " + GpQuote(gp) + " 2>&1";
    FILE* p = popen(cmd.c_str(), "r");
    std::string out;
    if (p) {
      char buf[512];
      while (std::fgets(buf, sizeof buf, p)) out += buf;
    }
    const int rc = p ? pclose(p) : -1;
    if (rc != 0 || !fs::exists(dir + "/" + name + ".png")) {
      ok = false;
      error = "gnuplot failed on " + gp + (out.empty() ? std::string(" (is gnuplot installed?)") : ": " + out);
      return false;
    }
    written.push_back(dir + "/" + name + ".png");
    return true;
  }
};

// A strip of example queries: query | top-3 candidates, green frame = correct, red = wrong.
// Failures first (evenly spread), then a few successes.
std::string WriteExamples(const std::string& path, const MethodResult& r, const EvalContext& c, int examples) {
  std::vector<size_t> fails, hits;
  for (size_t q = 0; q < r.rankings.size(); ++q) {
    if (c.gt.positives[q].empty()) continue;
    const bool hit = !r.rankings[q].empty() && IsCorrect(c.gt, q, r.rankings[q][0].ref);
    (hit ? hits : fails).push_back(q);
  }
  auto spread = [](const std::vector<size_t>& v, size_t n) {
    std::vector<size_t> o;
    for (size_t i = 0; i < std::min(n, v.size()); ++i) o.push_back(v[i * v.size() / std::min(n, v.size())]);
    return o;
  };
  const size_t n_fail = std::min(fails.size(), static_cast<size_t>(std::max(1, examples * 2 / 3)));
  std::vector<size_t> pick = spread(fails, n_fail);
  for (size_t q : spread(hits, static_cast<size_t>(examples) - pick.size())) pick.push_back(q);
  if (pick.empty()) return "";
  constexpr int kW = 200, kH = 150, kText = 22, kGap = 6;
  cv::Mat strip(static_cast<int>(pick.size()) * (kH + kText + kGap), 4 * (kW + kGap), CV_8UC3,
                cv::Scalar(255, 255, 255));
  auto tile = [&](const std::string& file, int row, int col, const std::string& caption, const cv::Scalar& frame) {
    cv::Mat img = ReadImage(file), small;
    cv::resize(img, small, cv::Size(kW - 8, kH - 8), 0, 0, cv::INTER_AREA);
    const int x = col * (kW + kGap), y = row * (kH + kText + kGap);
    cv::rectangle(strip, cv::Rect(x, y, kW, kH), frame, cv::FILLED);
    small.copyTo(strip(cv::Rect(x + 4, y + 4, kW - 8, kH - 8)));
    cv::putText(strip, caption, cv::Point(x + 2, y + kH + 16), cv::FONT_HERSHEY_SIMPLEX, 0.42, cv::Scalar(0, 0, 0), 1,
                cv::LINE_AA);
  };
  for (size_t i = 0; i < pick.size(); ++i) {
    const size_t q = pick[i];
    const int row = static_cast<int>(i);
    tile(c.query.files[q], row, 0, "query " + fs::path(c.query.files[q]).filename().string(),
         cv::Scalar(160, 160, 160));
    for (size_t k = 0; k < std::min<size_t>(3, r.rankings[q].size()); ++k) {
      const auto& cand = r.rankings[q][k];
      if (cand.ref < 0) continue;
      const bool ok = IsCorrect(c.gt, q, cand.ref);
      tile(c.reference.files[static_cast<size_t>(cand.ref)], row, static_cast<int>(k) + 1,
           fmt::format("{}. {} d={:.3f}", k + 1,
                       fs::path(c.reference.files[static_cast<size_t>(cand.ref)]).filename().string(), cand.distance),
           ok ? cv::Scalar(40, 170, 40) : cv::Scalar(30, 30, 210));
    }
  }
  if (!cv::imwrite(path, strip)) throw std::runtime_error("cannot write " + path);
  return path;
}

// Queries accepted by confidence >= `threshold` (a non-empty ranking only), the right ones among
// them, and the queries with ground truth.
struct Acceptance {
  size_t accepted = 0, correct = 0, with_gt = 0;
};
Acceptance AcceptedAt(const MethodResult& r, const GroundTruth& gt, float threshold) {
  Acceptance a;
  for (size_t q = 0; q < r.rankings.size(); ++q) {
    a.with_gt += gt.positives[q].empty() ? 0 : 1;
    if (r.rankings[q].empty() || !(r.confidence[q] >= threshold)) continue;
    ++a.accepted;
    a.correct += IsCorrect(gt, q, r.rankings[q][0].ref) ? 1 : 0;
  }
  return a;
}

// Mean squared error of the probability against "the best candidate is right", over queries
// with a non-empty ranking (NaN when none).
double Brier(const MethodResult& r, const GroundTruth& gt) {
  double sum = 0;
  size_t n = 0;
  for (size_t q = 0; q < r.rankings.size(); ++q) {
    if (r.rankings[q].empty() || std::isnan(r.confidence[q])) continue;
    const double e = r.confidence[q] - (IsCorrect(gt, q, r.rankings[q][0].ref) ? 1.0 : 0.0);
    sum += e * e;
    ++n;
  }
  return n == 0 ? std::nan("") : sum / static_cast<double>(n);
}

// metrics.json's "confidence" block of a method whose queries carry a calibrated probability.
nlohmann::json ConfidenceMetrics(const MethodResult& r, const GroundTruth& gt) {
  const auto curve = ConfidencePrCurve(r.rankings, r.confidence, gt);
  auto on_curve = [&](double v) { return curve.empty() ? nlohmann::json(nullptr) : nlohmann::json(v); };
  const Acceptance a = AcceptedAt(r, gt, 0.5f);
  auto ratio = [](size_t num, size_t den) {
    return den == 0 ? nlohmann::json(nullptr) : nlohmann::json(double(num) / double(den));
  };
  return {{"AUC-PR", on_curve(AucPr(curve))},
          {"R@100P", on_curve(RecallAt100Precision(curve))},
          {"R@99P", on_curve(RecallAtPrecision(curve, 0.99))},
          {"Brier", Num(Brier(r, gt))},
          {"accepted_at_0.5",
           {{"share", ratio(a.accepted, r.rankings.size())},
            {"precision", ratio(a.correct, a.accepted)},
            {"recall", ratio(a.correct, a.with_gt)}}}};
}

}  // namespace

nlohmann::json MethodMetrics(const MethodResult& r, const GroundTruth& gt) {
  const auto curve = PrecisionRecallCurve(r.rankings, gt);
  nlohmann::json m = {
      {"R@1", Num(RecallAtK(r.rankings, gt, 1))},
      {"R@5", Num(RecallAtK(r.rankings, gt, 5))},
      {"R@10", Num(RecallAtK(r.rankings, gt, 10))},
      {"R@20", Num(RecallAtK(r.rankings, gt, 20))},
      {"R@50", Num(RecallAtK(r.rankings, gt, 50))},
      {"AUC-PR", curve.empty() ? nlohmann::json(nullptr) : nlohmann::json(AucPr(curve))},
      {"R@100P", curve.empty() ? nlohmann::json(nullptr) : nlohmann::json(RecallAt100Precision(curve))},
      {"R@99P", curve.empty() ? nlohmann::json(nullptr) : nlohmann::json(RecallAtPrecision(curve, 0.99))},
      {"descriptor_dim", r.descriptor_dim > 0 ? nlohmann::json(r.descriptor_dim) : nlohmann::json(nullptr)},
      {"ms_per_image", Num(r.ms_per_image)},
      {"ms_per_image_1_thread", Num(r.ms_per_image_1_thread)},
      {"threads", r.threads > 0 ? nlohmann::json(r.threads) : nlohmann::json(nullptr)},
      {"ms_per_query", Num(r.ms_per_query)},
      {"inlier_ratio",
       {{"k5", InlierRatio(r.rankings, gt, 5, kMaxD)}, {"k10", InlierRatio(r.rankings, gt, 10, kMaxD)}}},
      {"spec", r.spec},
      {"note", r.note},
  };
  if (!r.confidence.empty()) m["confidence"] = ConfidenceMetrics(r, gt);
  return m;
}

nlohmann::json MetricsJson(const std::vector<MethodResult>& results, const EvalContext& context) {
  nlohmann::json j = context.description;
  if (!j.contains("range")) j["range"] = nullptr;  // every frame (no --range)
  j["methods"] = nlohmann::json::object();
  for (const auto& r : results) j["methods"][r.label] = MethodMetrics(r, context.gt);
  return j;
}

namespace {

// What the plots made: PNG files by method (label, png) and for all methods together.
struct Figures {
  std::vector<std::pair<std::string, std::string>> confusion, topk, strips;
  std::string pr_png, inlier5_png, inlier10_png;
  std::string confidence_pr_png;     // the curve by confidence, of methods that have one
  std::string plot_error;            // why some plots are missing (gnuplot failed or is absent)
  std::vector<std::string> written;  // every file made
};

// Each method's confusion matrix, top-10 matrix and example strip.
void PlotMethods(const std::string& out_dir, const std::vector<MethodResult>& results, const EvalContext& c,
                 const ReportOptions& options, Plotter* plot, Figures* f) {
  const size_t nr = c.reference.files.size(), nq = c.query.files.size();
  const std::string heat_common =
      "set xlabel 'query'\nset ylabel 'reference'\nset size ratio -1\nunset key\n"
      "set palette defined (0 'black', 1 'white')\nset yrange [] reverse\nset autoscale fix\n";
  for (const auto& r : results) {
    const std::string slug = Slug(r.label);
    const size_t br = (nr + options.max_matrix_side - 1) / options.max_matrix_side;
    const size_t bq = (nq + options.max_matrix_side - 1) / options.max_matrix_side;
    const std::string scale = fmt::format("using ($1*{}):($2*{}):3 ", bq, br);
    if (!r.distances.empty()) {
      auto [lo, hi] = std::minmax_element(r.distances.begin(), r.distances.end());
      std::vector<float> norm(r.distances.size());
      const float span = *hi > *lo ? *hi - *lo : 1.0f;
      for (size_t i = 0; i < norm.size(); ++i) norm[i] = (r.distances[i] - *lo) / span;
      WriteMatrix(out_dir + "/data/confusion_" + slug + ".dat", norm, nr, nq, options.max_matrix_side, false);
      if (plot->Run("confusion_" + slug, heat_common + "set title " + GpQuote(r.label + ": normalised distance") +
                                             "\nset cbrange [0:1]\nplot " +
                                             GpQuote(out_dir + "/data/confusion_" + slug + ".dat") + " matrix " +
                                             scale + "with image\n"))
        f->confusion.push_back({r.label, out_dir + "/confusion_" + slug + ".png"});
    }
    std::vector<float> bin(nr * nq, 0.0f);
    for (size_t q = 0; q < nq; ++q)
      for (size_t k = 0; k < std::min<size_t>(10, r.rankings[q].size()); ++k)
        if (r.rankings[q][k].ref >= 0) bin[static_cast<size_t>(r.rankings[q][k].ref) * nq + q] = 1.0f;
    WriteMatrix(out_dir + "/data/top10_" + slug + ".dat", bin, nr, nq, options.max_matrix_side, true);
    if (plot->Run("top10_" + slug, heat_common + "set title " + GpQuote(r.label + ": top-10 candidates") +
                                       "\nset palette defined (0 'white', 1 'black')\nset cbrange [0:1]\nplot " +
                                       GpQuote(out_dir + "/data/top10_" + slug + ".dat") + " matrix " + scale +
                                       "with image\n"))
      f->topk.push_back({r.label, out_dir + "/top10_" + slug + ".png"});
    const std::string ex = WriteExamples(out_dir + "/examples_" + slug + ".png", r, c, options.examples);
    if (!ex.empty()) {
      f->strips.push_back({r.label, ex});
      f->written.push_back(ex);
    }
  }
}

// The precision-recall and inlier-ratio curves of every method, one plot each.
void PlotCurves(const std::string& out_dir, const std::vector<MethodResult>& results, const EvalContext& c,
                const nlohmann::json& metrics, Plotter* plot, Figures* f) {
  std::string pr =
      "set title 'precision-recall (best match, distance threshold)'\nset xlabel 'recall'\n"
      "set ylabel 'precision'\nset xrange [0:1]\nset yrange [0:1.02]\nset key outside below\nset grid\nplot ";
  std::string in5 =
      "set xlabel 'd (frames from the diagonal)'\nset ylabel 'inlier ratio'\nset xrange [0:20]\n"
      "set yrange [0:1]\nset key outside below\nset grid\n";
  std::string in10 = in5;
  in5 += "set title 'inlier ratio of the k = 5 best candidates'\nplot ";
  in10 += "set title 'inlier ratio of the k = 10 best candidates'\nplot ";
  for (size_t i = 0; i < results.size(); ++i) {
    const auto& r = results[i];
    const std::string slug = Slug(r.label), sep = i ? ", " : "";
    std::ostringstream prd, ind;
    for (const auto& p : PrecisionRecallCurve(r.rankings, c.gt)) prd << p.recall << " " << p.precision << "\n";
    WriteFile(out_dir + "/data/pr_" + slug + ".dat", prd.str().empty() ? "0 0\n" : prd.str());
    const auto m = metrics["methods"][r.label];
    for (int d = 0; d <= kMaxD; ++d)
      ind << d << " " << m["inlier_ratio"]["k5"][d].get<double>() << " " << m["inlier_ratio"]["k10"][d].get<double>()
          << "\n";
    WriteFile(out_dir + "/data/inlier_" + slug + ".dat", ind.str());
    const std::string prf = GpQuote(out_dir + "/data/pr_" + slug + ".dat"),
                      inf = GpQuote(out_dir + "/data/inlier_" + slug + ".dat");
    pr += sep + prf + " using 1:2 with steps lw 2 title " + GpQuote(r.label);
    in5 += sep + inf + " using 1:2 with linespoints lw 2 title " + GpQuote(r.label);
    in10 += sep + inf + " using 1:3 with linespoints lw 2 title " + GpQuote(r.label);
  }
  if (!results.empty()) {
    if (plot->Run("precision_recall", pr + "\n")) f->pr_png = out_dir + "/precision_recall.png";
    if (plot->Run("inlier_k5", in5 + "\n")) f->inlier5_png = out_dir + "/inlier_k5.png";
    if (plot->Run("inlier_k10", in10 + "\n")) f->inlier10_png = out_dir + "/inlier_k10.png";
  }
}

bool HasConfidence(const std::vector<MethodResult>& results) {
  return std::any_of(results.begin(), results.end(), [](const MethodResult& r) { return !r.confidence.empty(); });
}

// Precision-recall by confidence threshold of every method that has a confidence, one plot.
void PlotConfidence(const std::string& out_dir, const std::vector<MethodResult>& results, const EvalContext& c,
                    Plotter* plot, Figures* f) {
  if (!HasConfidence(results)) return;
  std::string gp =
      "set title 'precision-recall (best match, confidence threshold)'\nset xlabel 'recall'\n"
      "set ylabel 'precision'\nset xrange [0:1]\nset yrange [0:1.02]\nset key outside below\nset grid\nplot ";
  std::string sep;
  for (const auto& r : results) {
    if (r.confidence.empty()) continue;
    std::ostringstream d;
    for (const auto& p : ConfidencePrCurve(r.rankings, r.confidence, c.gt)) d << p.recall << " " << p.precision << "\n";
    const std::string path = out_dir + "/data/pr_confidence_" + Slug(r.label) + ".dat";
    WriteFile(path, d.str().empty() ? "0 0\n" : d.str());
    gp += sep + GpQuote(path) + " using 1:2 with steps lw 2 title " + GpQuote(r.label);
    sep = ", ";
  }
  if (plot->Run("confidence_precision_recall", gp + "\n"))
    f->confidence_pr_png = out_dir + "/confidence_precision_recall.png";
}

// The report: one HTML file, images inlined, no external resources.
std::string ReportHtml(const std::vector<MethodResult>& results, const EvalContext& c, const nlohmann::json& metrics,
                       const Figures& f) {
  const size_t nr = c.reference.files.size(), nq = c.query.files.size();
  std::ostringstream h;
  auto img = [&](const std::string& png, const std::string& alt) {
    return "<img alt=\"" + HtmlEscape(alt) + "\" src=\"data:image/png;base64," + Base64File(png) + "\">";
  };
  auto cell = [](const nlohmann::json& v, const char* f) {
    return v.is_null() ? std::string("–") : fmt::format(fmt::runtime(f), v.get<double>());
  };
  h << "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n"
    << "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
    << "<title>Revisit evaluation</title>\n<style>\n"
    << "body{font-family:system-ui,sans-serif;max-width:1200px;margin:1.5em auto;padding:0 1em;color:#222}\n"
    << "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}\n"
    << "th:first-child,td:first-child{text-align:left}img{max-width:100%;height:auto}\n"
    << ".row{display:grid;grid-template-columns:repeat(2,minmax(0,1fr));gap:1em}.row figure{margin:0}\n"
    << "@media (max-width:700px){.row{grid-template-columns:1fr}}\n"
    << "figcaption{font-size:.9em;color:#555}code{background:#f3f3f3;padding:0 .2em}.note{color:#a33}\n"
    << "</style></head><body>\n<h1>Revisit place-recognition evaluation</h1>\n";
  h << "<p>Reference <code>" << HtmlEscape(c.reference.dir) << "</code> (" << nr << " images), query <code>"
    << HtmlEscape(c.query.dir) << "</code> (" << nq
    << " images). Ground truth: " << HtmlEscape(c.description.value("ground_truth", std::string("?")));
  if (c.description.contains("tolerance")) h << ", tolerance ±" << c.description["tolerance"].dump() << " frames";
  if (c.description.contains("radius")) h << ", radius " << c.description["radius"].dump() << " m";
  if (c.description.contains("range") && c.description["range"].is_array())
    h << ", frames " << c.description["range"][0].get<long>() << "–" << c.description["range"][1].get<long>() - 1;
  h << ".</p>\n";
  if (!f.plot_error.empty()) h << "<p class=\"note\">Plots missing: " << HtmlEscape(f.plot_error) << "</p>\n";
  // With a confidence, a column group of its figures ends the table (the header takes two rows).
  const bool conf = HasConfidence(results);
  const std::string th = conf ? "<th rowspan=\"2\">" : "<th>";
  h << "<h2>Metrics</h2>\n<table><tr>";
  for (const char* col : {"method", "R@1", "R@5", "R@10", "R@20", "AUC-PR", "R@100P", "R@99P", "dim",
                          "ms/image (all threads)", "ms/image (1 thread)", "ms/query search"})
    h << th << col << "</th>";
  if (conf) h << "<th colspan=\"3\">confidence</th></tr>\n<tr><th>AUC-PR</th><th>R@99P</th><th>Brier</th>";
  h << "</tr>\n";
  for (const auto& r : results) {
    const auto& m = metrics["methods"][r.label];
    h << "<tr><td>" << HtmlEscape(r.label) << "</td><td>" << cell(m["R@1"], "{:.3f}") << "</td><td>"
      << cell(m["R@5"], "{:.3f}") << "</td><td>" << cell(m["R@10"], "{:.3f}") << "</td><td>"
      << cell(m["R@20"], "{:.3f}") << "</td><td>" << cell(m["AUC-PR"], "{:.3f}") << "</td><td>"
      << cell(m["R@100P"], "{:.3f}") << "</td><td>" << cell(m["R@99P"], "{:.3f}") << "</td><td>"
      << (m["descriptor_dim"].is_null() ? "–" : m["descriptor_dim"].dump()) << "</td><td>"
      << cell(m["ms_per_image"], "{:.2f}") << "</td><td>" << cell(m["ms_per_image_1_thread"], "{:.2f}") << "</td><td>"
      << cell(m["ms_per_query"], "{:.3f}") << "</td>";
    if (conf) {
      const nlohmann::json none, &k = m.contains("confidence") ? m["confidence"] : none;
      for (const char* key : {"AUC-PR", "R@99P", "Brier"})
        h << "<td>" << cell(k.is_null() ? none : k[key], "{:.3f}") << "</td>";
    }
    h << "</tr>\n";
  }
  h << "</table>\n<ul>\n";
  for (const auto& r : results)
    h << "<li><b>" << HtmlEscape(r.label) << "</b> (<code>" << HtmlEscape(r.spec) << "</code>): " << HtmlEscape(r.note)
      << "</li>\n";
  h << "</ul>\n";
  auto figures = [&](const std::vector<std::pair<std::string, std::string>>& figs, const std::string& title,
                     const std::string& text) {
    if (figs.empty()) return;
    h << "<h2>" << title << "</h2>\n<p>" << text << "</p>\n<div class=\"row\">\n";
    for (const auto& [label, png] : figs)
      h << "<figure>" << img(png, title + " " + label) << "<figcaption>" << HtmlEscape(label)
        << "</figcaption></figure>\n";
    h << "</div>\n";
  };
  std::vector<std::pair<std::string, std::string>> curves;
  if (!f.pr_png.empty()) curves.push_back({"precision-recall", f.pr_png});
  if (!f.confidence_pr_png.empty()) curves.push_back({"precision-recall by confidence", f.confidence_pr_png});
  figures(curves, "Precision-recall",
          std::string("Each query's best match is accepted when its distance is below a threshold; the curve sweeps "
                      "the threshold.") +
              (f.confidence_pr_png.empty() ? ""
                                           : " By confidence: accepted when the calibrated probability that the best "
                                             "match is right is at least a threshold (methods that have one)."));
  curves.clear();
  if (!f.inlier5_png.empty()) curves.push_back({"k = 5", f.inlier5_png});
  if (!f.inlier10_png.empty()) curves.push_back({"k = 10", f.inlier10_png});
  figures(curves, "Inlier ratio",
          "Of each query's k best candidates, the fraction within d frames of the true place (the diagonal).");
  figures(f.confusion, "Confusion matrices",
          "Distance of every reference (rows) to every query (columns), scaled to 0..1 per method; dark = similar. "
          "A good method shows a dark diagonal.");
  figures(f.topk, "Top-10 candidates", "Black: the reference is among the query's 10 best candidates.");
  if (!f.strips.empty()) {
    h << "<h2>Example queries</h2>\n<p>Each row: a query, then its three best candidates; green frame = correct "
         "place, red = wrong. Failures first.</p>\n";
    for (const auto& [label, png] : f.strips)
      h << "<h3>" << HtmlEscape(label) << "</h3>\n" << img(png, "examples " + label) << "\n";
  }
  h << "</body></html>\n";
  return h.str();
}

}  // namespace

std::string ConfidenceSamplesJson(const std::vector<MethodResult>& results, const GroundTruth& gt) {
  auto num = [](float v) { return std::isfinite(v) ? fmt::format("{}", v) : std::string("null"); };
  std::string out;
  for (const auto& r : results) {
    if (r.confidence_features.empty()) continue;
    if (r.confidence_features.size() != r.rankings.size())
      throw std::runtime_error(r.label + ": " + std::to_string(r.confidence_features.size()) +
                               " confidence features for " + std::to_string(r.rankings.size()) + " queries");
    out += (out.empty() ? "{\n  " : ",\n  ") + nlohmann::json(r.label).dump() + ": [";
    for (size_t q = 0; q < r.rankings.size(); ++q) {
      const auto& f = r.confidence_features[q];
      const bool ranked = !r.rankings[q].empty();
      out += fmt::format("{}\n    [{}, {}, {}, {}]", q ? "," : "", ranked ? num(f.best) : "null",
                         ranked ? num(f.margin) : "null", ranked && IsCorrect(gt, q, r.rankings[q][0].ref) ? 1 : 0,
                         gt.positives[q].empty() ? 0 : 1);
    }
    out += "\n  ]";
  }
  return out.empty() ? out : out + "\n}\n";
}

std::vector<std::string> WriteReport(const std::string& out_dir, const std::vector<MethodResult>& results,
                                     const EvalContext& c, const nlohmann::json& metrics,
                                     const ReportOptions& options) {
  fs::create_directories(out_dir + "/data");
  WriteFile(out_dir + "/metrics.json", metrics.dump(2) + "\n");
  std::vector<std::string> written{out_dir + "/metrics.json"};
  if (const std::string samples = ConfidenceSamplesJson(results, c.gt); !samples.empty()) {
    WriteFile(out_dir + "/confidence_samples.json", samples);
    written.push_back(out_dir + "/confidence_samples.json");
  }
  Figures figures;
  if (options.plots) {
    Plotter plot;
    plot.dir = out_dir;
    PlotMethods(out_dir, results, c, options, &plot, &figures);
    PlotCurves(out_dir, results, c, metrics, &plot, &figures);
    PlotConfidence(out_dir, results, c, &plot, &figures);
    written.insert(written.end(), figures.written.begin(), figures.written.end());
    written.insert(written.end(), plot.written.begin(), plot.written.end());
    if (!plot.ok) figures.plot_error = plot.error;
  }
  WriteFile(out_dir + "/report.html", ReportHtml(results, c, metrics, figures));
  written.push_back(out_dir + "/report.html");
  return written;
}

}  // namespace revisit::eval
