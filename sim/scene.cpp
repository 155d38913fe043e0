// Scene files -> Scene. Every field is checked; errors name file, JSON path and reason.
#include "sim/scene.hpp"

#include "install/paths.hpp"

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <stdexcept>
#include <utility>

#include <nlohmann/json.hpp>

namespace qualm::sim {
namespace {

using nlohmann::json;

// A position in a JSON document, for error messages: "scenes/x.json: tasks[2].goal: reason".
struct Where {
  std::string file;
  std::string path;

  Where operator[](const std::string& key) const {
    return {file, path.empty() ? key : path + "." + key};
  }
  Where operator[](std::size_t i) const { return {file, path + "[" + std::to_string(i) + "]"}; }
  [[noreturn]] void fail(const std::string& reason) const {
    throw std::runtime_error(file + ": " + (path.empty() ? "(top level)" : path) + ": " + reason);
  }
};

const json& need(const json& j, const std::string& key, const Where& w) {
  if (!j.is_object()) w.fail("expected an object");
  auto it = j.find(key);
  if (it == j.end()) w[key].fail("missing required field");
  return *it;
}

float number(const json& j, const Where& w) {
  if (!j.is_number()) w.fail("expected a number, got " + j.dump());
  return j.get<float>();
}

std::string string(const json& j, const Where& w) {
  if (!j.is_string()) w.fail("expected a string, got " + j.dump());
  return j.get<std::string>();
}

std::vector<float> numbers(const json& j, const Where& w, std::size_t min_n, std::size_t max_n) {
  if (!j.is_array() || j.size() < min_n || j.size() > max_n)
    w.fail("expected an array of " +
           (min_n == max_n ? std::to_string(min_n)
                           : std::to_string(min_n) + ".." + std::to_string(max_n)) +
           " numbers, got " + j.dump());
  std::vector<float> out;
  for (std::size_t i = 0; i < j.size(); ++i) out.push_back(number(j[i], w[i]));
  return out;
}

Eigen::Vector2f vec2(const json& j, const Where& w) {
  auto v = numbers(j, w, 2, 2);
  return {v[0], v[1]};
}

Eigen::Vector3f vec3(const json& j, const Where& w) {
  auto v = numbers(j, w, 3, 3);
  return {v[0], v[1], v[2]};
}

Eigen::Vector3f color(const json& j, const Where& w) {
  Eigen::Vector3f c = vec3(j, w);
  if ((c.array() < 0.f).any() || (c.array() > 1.f).any())
    w.fail("colour components must be in [0, 1]");
  return c;
}

Eigen::Vector2f interval(const json& j, const Where& w) {
  Eigen::Vector2f v = vec2(j, w);
  if (v[0] > v[1]) w.fail("interval [lo, hi] has lo > hi");
  return v;
}

void check_keys(const json& j, const Where& w, std::initializer_list<const char*> allowed) {
  if (!j.is_object()) w.fail("expected an object");
  for (auto it = j.begin(); it != j.end(); ++it) {
    bool ok = false;
    for (const char* a : allowed) ok = ok || it.key() == a;
    if (!ok) w[it.key()].fail("unknown field");
  }
}

Pattern pattern(const json& j, const Where& w) {
  std::string s = string(j, w);
  if (s == "solid") return Pattern::Solid;
  if (s == "checker") return Pattern::Checker;
  if (s == "wood") return Pattern::Wood;
  if (s == "stripes") return Pattern::Stripes;
  if (s == "noise") return Pattern::Noise;
  w.fail("unknown pattern '" + s + "' (solid, checker, wood, stripes, noise)");
}

Shape shape(const json& j, const Where& w) {
  std::string s = string(j, w);
  if (s == "box") return Shape::Box;
  if (s == "sphere") return Shape::Sphere;
  if (s == "cylinder") return Shape::Cylinder;
  if (s == "capsule") return Shape::Capsule;
  w.fail("unknown shape '" + s + "' (box, sphere, cylinder, capsule)");
}

// Material fields merged over a base: color, pattern, color2, pattern_scale.
Material material(const json& j, const Where& w, Material base = {}) {
  if (j.contains("color")) base.color = color(j["color"], w["color"]);
  if (j.contains("pattern")) base.pattern = pattern(j["pattern"], w["pattern"]);
  if (j.contains("color2")) base.color2 = color(j["color2"], w["color2"]);
  if (j.contains("pattern_scale")) {
    base.pattern_scale = number(j["pattern_scale"], w["pattern_scale"]);
    if (base.pattern_scale <= 0.f) w["pattern_scale"].fail("must be > 0");
  }
  return base;
}

Eigen::Vector3f shape_size(Shape s, const json& j, const Where& w) {
  std::size_t n = s == Shape::Box ? 3 : s == Shape::Sphere ? 1 : 2;
  auto v = numbers(j, w, n, n);
  for (float x : v)
    if (x <= 0.f || x > 0.5f) w.fail("sizes must be in (0, 0.5] metres");
  v.resize(3, 0.f);
  return {v[0], v[1], v[2]};
}

Lighting lighting(const json& j, const Where& w, Lighting base) {
  check_keys(
      j, w,
      {"direction", "intensity", "ambient", "light_color", "background_top", "background_bottom"});
  if (j.contains("direction")) {
    base.direction = vec3(j["direction"], w["direction"]);
    if (base.direction.norm() < 1e-6f) w["direction"].fail("must not be zero");
  }
  if (j.contains("intensity")) base.intensity = number(j["intensity"], w["intensity"]);
  if (j.contains("ambient")) base.ambient = number(j["ambient"], w["ambient"]);
  if (j.contains("light_color")) base.light_color = color(j["light_color"], w["light_color"]);
  if (j.contains("background_top"))
    base.background_top = color(j["background_top"], w["background_top"]);
  if (j.contains("background_bottom"))
    base.background_bottom = color(j["background_bottom"], w["background_bottom"]);
  return base;
}

// FNV-1a of a scene file's content as parsed (so whitespace and key order do not count),
// without its free-text "description", which changes no episode.
std::uint64_t content_digest(json j, std::uint64_t h = 1469598103934665603ull) {
  if (j.is_object()) j.erase("description");
  for (const unsigned char c : j.dump()) h = (h ^ c) * 1099511628211ull;
  return h;
}

json read_json(const std::filesystem::path& p) {
  std::ifstream in(p);
  if (!in) throw std::runtime_error(p.string() + ": cannot open file");
  try {
    return json::parse(in);
  } catch (const json::parse_error& e) {
    throw std::runtime_error(p.string() + ": invalid JSON: " + e.what());
  }
}

struct CatalogObject {
  Shape shape;
  Eigen::Vector3f size;
  Material material;
  float mass;
};

struct TaskDef {
  std::string name, instruction;
  std::vector<std::string> unseen;
  std::map<std::string, Region> placements;
  std::map<std::string, Eigen::Vector2f> yaw;  // per-object yaw range overrides
  std::map<std::string, float> drawer_open;
  std::vector<Predicate> goal;
};

struct SuiteDef {
  std::string file;
  std::uint64_t digest = 0;  // of the file's content (content_digest)
  std::string name;
  int max_steps = 300;
  std::vector<FixtureSpec> fixtures;
  std::vector<ObjectSpec> objects;  // regions filled per task
  std::vector<NamedRegion> regions;
  std::vector<TaskDef> tasks;
};

struct ShiftDef {
  std::string file;
  std::uint64_t digest = 0;
  std::string name, description;
  json default_ops;  // may be null
  std::map<std::string, json> suite_ops;
};

Eigen::Vector2f fixture_pos(const Scene& s, const std::string& name) {
  const FixtureSpec* f = s.fixture(name);
  return f ? f->pos : Eigen::Vector2f::Zero();
}

}  // namespace

const ObjectSpec* Scene::object(const std::string& name) const {
  for (const auto& o : objects)
    if (o.name == name) return &o;
  return nullptr;
}
const FixtureSpec* Scene::fixture(const std::string& name) const {
  for (const auto& f : fixtures)
    if (f.name == name) return &f;
  return nullptr;
}
const NamedRegion* Scene::region(const std::string& name) const {
  for (const auto& r : regions)
    if (r.name == name) return &r;
  return nullptr;
}
Eigen::Vector2f Scene::region_center(const NamedRegion& r) const {
  return (r.relative_to.empty() ? Eigen::Vector2f::Zero() : fixture_pos(*this, r.relative_to)) +
         r.offset;
}

SuiteName parse_suite_name(const std::string& name) {
  SuiteName out;
  auto dash = name.find('-');
  out.base = name.substr(0, dash);
  if (out.base.empty()) throw std::invalid_argument("empty suite name in '" + name + "'");
  if (dash != std::string::npos) {
    std::string rest = name.substr(dash + 1);
    std::size_t start = 0;
    while (true) {
      auto plus = rest.find('+', start);
      std::string s =
          rest.substr(start, plus == std::string::npos ? std::string::npos : plus - start);
      if (s.empty()) throw std::invalid_argument("empty shift name in suite '" + name + "'");
      out.shifts.push_back(s);
      if (plus == std::string::npos) break;
      start = plus + 1;
    }
  }
  return out;
}

std::string default_scene_directory() { return install::scene_dir(); }

struct SceneLibrary::Impl {
  std::map<std::string, CatalogObject> catalog;
  std::map<std::string, Material> fixture_materials;
  Environment environment;
  std::map<std::string, SuiteDef> suites;
  std::map<std::string, ShiftDef> shifts;
  std::uint64_t catalog_digest = 0;

  void load_catalog(const std::filesystem::path& p);
  void load_suite(const std::filesystem::path& p);
  void load_shift(const std::filesystem::path& p);
  void validate_shift_ops(const json& ops, const Where& w, const SuiteDef* suite) const;
  void apply_shift(Scene& s, const ShiftDef& shift, const json& ops) const;
};

void SceneLibrary::Impl::load_catalog(const std::filesystem::path& p) {
  json j = read_json(p);
  catalog_digest = content_digest(j);
  Where w{p.string(), ""};
  check_keys(j, w, {"objects", "fixtures", "environment"});
  const json& objs = need(j, "objects", w);
  if (!objs.is_object() || objs.empty()) w["objects"].fail("expected a non-empty object");
  for (auto it = objs.begin(); it != objs.end(); ++it) {
    Where wo = w["objects"][it.key()];
    const json& o = it.value();
    check_keys(o, wo,
               {"shape", "size", "color", "pattern", "color2", "pattern_scale", "mass", "words"});
    CatalogObject c;
    c.shape = shape(need(o, "shape", wo), wo["shape"]);
    c.size = shape_size(c.shape, need(o, "size", wo), wo["size"]);
    need(o, "color", wo);
    c.material = material(o, wo);
    c.mass = o.contains("mass") ? number(o["mass"], wo["mass"]) : 0.1f;
    if (c.mass <= 0.f) wo["mass"].fail("must be > 0");
    if (c.shape != Shape::Sphere &&
        std::min(c.size[0], c.shape == Shape::Box ? c.size[1] : 1.f) > 0.04f)
      wo["size"].fail("too wide for the gripper (narrowest half width must be <= 0.04 m)");
    catalog[it.key()] = c;
  }
  const json& fx = need(j, "fixtures", w);
  for (const char* t : {"plate", "bowl", "basket", "cabinet"}) {
    const json& f = need(fx, t, w["fixtures"]);
    check_keys(f, w["fixtures"][t], {"color", "pattern", "color2", "pattern_scale"});
    fixture_materials[t] = material(f, w["fixtures"][t]);
  }
  const json& env = need(j, "environment", w);
  check_keys(env, w["environment"], {"table", "lighting"});
  environment.table = material(need(env, "table", w["environment"]), w["environment"]["table"]);
  environment.lighting =
      lighting(need(env, "lighting", w["environment"]), w["environment"]["lighting"], Lighting{});
}

void SceneLibrary::Impl::load_suite(const std::filesystem::path& p) {
  json j = read_json(p);
  Where w{p.string(), ""};
  check_keys(j, w, {"suite", "max_steps", "fixtures", "objects", "regions", "tasks"});
  SuiteDef s;
  s.file = p.string();
  s.digest = content_digest(j);
  s.name = string(need(j, "suite", w), w["suite"]);
  if (s.name.empty() || s.name.find_first_of("-+ ") != std::string::npos)
    w["suite"].fail("suite names must be non-empty and contain no '-', '+' or spaces");
  if (suites.count(s.name)) w["suite"].fail("suite '" + s.name + "' defined twice");
  // Checked before the cast: a float beyond int's range does not convert.
  const float max_steps = number(need(j, "max_steps", w), w["max_steps"]);
  if (!(max_steps >= 10 && max_steps <= 5000)) w["max_steps"].fail("must be in [10, 5000]");
  s.max_steps = static_cast<int>(max_steps);

  auto has_fixture = [&](const std::string& n) {
    for (const auto& f : s.fixtures)
      if (f.name == n) return true;
    return false;
  };
  auto has_object = [&](const std::string& n) {
    for (const auto& o : s.objects)
      if (o.name == n) return true;
    return false;
  };

  const json& fx = need(j, "fixtures", w);
  if (!fx.is_array()) w["fixtures"].fail("expected an array");
  for (std::size_t i = 0; i < fx.size(); ++i) {
    Where wf = w["fixtures"][i];
    check_keys(fx[i], wf, {"name", "type", "pos", "color", "pattern", "color2", "pattern_scale"});
    FixtureSpec f;
    f.name = string(need(fx[i], "name", wf), wf["name"]);
    if (has_fixture(f.name)) wf["name"].fail("duplicate fixture name '" + f.name + "'");
    std::string type = string(need(fx[i], "type", wf), wf["type"]);
    if (type == "plate")
      f.type = FixtureType::Plate;
    else if (type == "bowl")
      f.type = FixtureType::Bowl;
    else if (type == "basket")
      f.type = FixtureType::Basket;
    else if (type == "cabinet")
      f.type = FixtureType::Cabinet;
    else
      wf["type"].fail("unknown fixture type '" + type + "' (plate, bowl, basket, cabinet)");
    f.pos = vec2(need(fx[i], "pos", wf), wf["pos"]);
    if (std::abs(f.pos.x()) > 0.3f || std::abs(f.pos.y()) > 0.4f)
      wf["pos"].fail("outside the table (|x| <= 0.3, |y| <= 0.4)");
    f.material = material(fx[i], wf, fixture_materials.at(type));
    s.fixtures.push_back(f);
  }

  const json& ob = need(j, "objects", w);
  if (!ob.is_array() || ob.empty()) w["objects"].fail("expected a non-empty array");
  for (std::size_t i = 0; i < ob.size(); ++i) {
    Where wo = w["objects"][i];
    check_keys(ob[i], wo, {"name", "kind"});
    ObjectSpec o;
    o.name = string(need(ob[i], "name", wo), wo["name"]);
    if (has_object(o.name) || has_fixture(o.name))
      wo["name"].fail("duplicate name '" + o.name + "'");
    o.kind = string(need(ob[i], "kind", wo), wo["kind"]);
    auto c = catalog.find(o.kind);
    if (c == catalog.end())
      wo["kind"].fail("unknown object kind '" + o.kind + "' (see catalog.json)");
    o.shape = c->second.shape;
    o.size = c->second.size;
    o.material = c->second.material;
    o.mass = c->second.mass;
    s.objects.push_back(o);
  }

  if (j.contains("regions")) {
    const json& rg = j["regions"];
    if (!rg.is_array()) w["regions"].fail("expected an array");
    for (std::size_t i = 0; i < rg.size(); ++i) {
      Where wr = w["regions"][i];
      check_keys(rg[i], wr, {"name", "relative_to", "offset", "half"});
      NamedRegion r;
      r.name = string(need(rg[i], "name", wr), wr["name"]);
      if (rg[i].contains("relative_to")) {
        r.relative_to = string(rg[i]["relative_to"], wr["relative_to"]);
        if (!has_fixture(r.relative_to))
          wr["relative_to"].fail("unknown fixture '" + r.relative_to + "'");
      }
      r.offset = vec2(need(rg[i], "offset", wr), wr["offset"]);
      r.half = vec2(need(rg[i], "half", wr), wr["half"]);
      if ((r.half.array() <= 0.f).any()) wr["half"].fail("half sizes must be > 0");
      s.regions.push_back(r);
    }
  }
  auto has_region = [&](const std::string& n) {
    for (const auto& r : s.regions)
      if (r.name == n) return true;
    return false;
  };
  auto fixture_type = [&](const std::string& n) {
    for (const auto& f : s.fixtures)
      if (f.name == n) return f.type;
    return FixtureType::Distractor;
  };

  const json& tk = need(j, "tasks", w);
  if (!tk.is_array() || tk.empty()) w["tasks"].fail("expected a non-empty array");
  for (std::size_t i = 0; i < tk.size(); ++i) {
    Where wt = w["tasks"][i];
    const json& t = tk[i];
    check_keys(t, wt,
               {"name", "instruction", "unseen_instructions", "placements", "fixtures", "goal"});
    TaskDef d;
    d.name = string(need(t, "name", wt), wt["name"]);
    d.instruction = string(need(t, "instruction", wt), wt["instruction"]);
    if (d.instruction.empty()) wt["instruction"].fail("must not be empty");
    const json& un = need(t, "unseen_instructions", wt);
    if (!un.is_array() || un.empty())
      wt["unseen_instructions"].fail("expected a non-empty array of strings");
    for (std::size_t k = 0; k < un.size(); ++k) {
      d.unseen.push_back(string(un[k], wt["unseen_instructions"][k]));
      if (d.unseen.back() == d.instruction)
        wt["unseen_instructions"][k].fail("equals the training instruction");
    }
    const json& pl = need(t, "placements", wt);
    for (const auto& o : s.objects) {
      Where wp = wt["placements"][o.name];
      if (!pl.contains(o.name)) wp.fail("missing placement for object '" + o.name + "'");
      const json& r = pl[o.name];
      check_keys(r, wp, {"x", "y", "relative_to", "support", "yaw"});
      Region reg;
      Eigen::Vector2f x = interval(need(r, "x", wp), wp["x"]);
      Eigen::Vector2f y = interval(need(r, "y", wp), wp["y"]);
      reg.lo = {x[0], y[0]};
      reg.hi = {x[1], y[1]};
      if (r.contains("relative_to")) {
        reg.relative_to = string(r["relative_to"], wp["relative_to"]);
        if (!has_fixture(reg.relative_to))
          wp["relative_to"].fail("unknown fixture '" + reg.relative_to + "'");
      }
      if (r.contains("support")) {
        reg.support = string(r["support"], wp["support"]);
        if (!has_fixture(reg.support)) wp["support"].fail("unknown fixture '" + reg.support + "'");
        if (fixture_type(reg.support) == FixtureType::Basket)
          wp["support"].fail("objects cannot start in a basket");
      }
      if (r.contains("yaw")) {
        Eigen::Vector2f yaw = interval(r["yaw"], wp["yaw"]);
        d.yaw[o.name] = yaw;
      }
      d.placements[o.name] = reg;
    }
    for (auto it = pl.begin(); it != pl.end(); ++it)
      if (!has_object(it.key())) wt["placements"][it.key()].fail("no such object in the suite");
    if (t.contains("fixtures")) {
      const json& fo = t["fixtures"];
      for (auto it = fo.begin(); it != fo.end(); ++it) {
        Where wf = wt["fixtures"][it.key()];
        if (fixture_type(it.key()) != FixtureType::Cabinet)
          wf.fail("only cabinets have per-task settings (drawer_open)");
        check_keys(it.value(), wf, {"drawer_open"});
        float v = number(need(it.value(), "drawer_open", wf), wf["drawer_open"]);
        if (v < 0.f || v > 0.13f) wf["drawer_open"].fail("must be in [0, 0.13] metres");
        d.drawer_open[it.key()] = v;
      }
    }
    const json& g = need(t, "goal", wt);
    if (!g.is_array() || g.empty()) wt["goal"].fail("expected a non-empty array of predicates");
    for (std::size_t k = 0; k < g.size(); ++k) {
      Where wg = wt["goal"][k];
      if (!g[k].is_array() || g[k].size() < 2) wg.fail("expected [\"predicate\", args...]");
      std::string type = string(g[k][0], wg[0]);
      Predicate p;
      std::size_t nargs = 2;
      if (type == "on")
        p.type = PredicateType::On;
      else if (type == "in")
        p.type = PredicateType::In;
      else if (type == "near")
        p.type = PredicateType::Near;
      else if (type == "drawer_open")
        p.type = PredicateType::DrawerOpen, nargs = 1;
      else if (type == "drawer_closed")
        p.type = PredicateType::DrawerClosed, nargs = 1;
      else
        wg[0].fail("unknown predicate '" + type + "' (on, in, near, drawer_open, drawer_closed)");
      if (g[k].size() != nargs + 1)
        wg.fail("predicate '" + type + "' takes " + std::to_string(nargs) + " argument(s)");
      p.a = string(g[k][1], wg[1]);
      if (nargs == 2) p.b = string(g[k][2], wg[2]);
      switch (p.type) {
        case PredicateType::On:
          if (!has_object(p.a)) wg[1].fail("unknown object '" + p.a + "'");
          if (!has_fixture(p.b) || (fixture_type(p.b) != FixtureType::Plate &&
                                    fixture_type(p.b) != FixtureType::Cabinet))
            wg[2].fail("'" + p.b + "' is not a plate or cabinet of this suite");
          break;
        case PredicateType::In:
          if (!has_object(p.a)) wg[1].fail("unknown object '" + p.a + "'");
          if (!has_fixture(p.b) || fixture_type(p.b) == FixtureType::Plate)
            wg[2].fail("'" + p.b + "' is not a bowl, basket or cabinet (drawer) of this suite");
          break;
        case PredicateType::Near:
          if (!has_object(p.a)) wg[1].fail("unknown object '" + p.a + "'");
          if (!has_region(p.b)) wg[2].fail("unknown region '" + p.b + "'");
          break;
        default:
          if (fixture_type(p.a) != FixtureType::Cabinet)
            wg[1].fail("'" + p.a + "' is not a cabinet of this suite");
      }
      d.goal.push_back(p);
    }
    s.tasks.push_back(std::move(d));
  }
  suites[s.name] = std::move(s);
}

void SceneLibrary::Impl::validate_shift_ops(const json& ops, const Where& w,
                                            const SuiteDef* suite) const {
  check_keys(ops, w,
             {"swap_fixtures", "swap_objects", "move_fixtures", "offset_objects", "table",
              "lighting", "distractors", "targets", "instructions"});
  auto pairs = [&](const char* key, bool fixtures) {
    if (!ops.contains(key)) return;
    const json& a = ops[key];
    if (!a.is_array()) w[key].fail("expected an array of [name, name] pairs");
    for (std::size_t i = 0; i < a.size(); ++i) {
      if (!a[i].is_array() || a[i].size() != 2) w[key][i].fail("expected [name, name]");
      for (std::size_t k = 0; k < 2; ++k) {
        std::string n = string(a[i][k], w[key][i][k]);
        if (!suite) continue;
        bool found = false;
        if (fixtures) {
          for (const auto& f : suite->fixtures) found = found || f.name == n;
        } else {
          for (const auto& o : suite->objects) found = found || o.name == n;
        }
        if (!found)
          w[key][i][k].fail("no " + std::string(fixtures ? "fixture" : "object") + " '" + n +
                            "' in suite " + suite->name);
      }
    }
  };
  pairs("swap_fixtures", true);
  pairs("swap_objects", false);
  if (ops.contains("move_fixtures")) {
    for (auto it = ops["move_fixtures"].begin(); it != ops["move_fixtures"].end(); ++it)
      vec2(it.value(), w["move_fixtures"][it.key()]);
  }
  if (ops.contains("offset_objects")) vec2(ops["offset_objects"], w["offset_objects"]);
  if (ops.contains("table")) material(ops["table"], w["table"]);
  if (ops.contains("lighting")) lighting(ops["lighting"], w["lighting"], Lighting{});
  if (ops.contains("distractors")) {
    const json& d = ops["distractors"];
    if (!d.is_array()) w["distractors"].fail("expected an array");
    for (std::size_t i = 0; i < d.size(); ++i) {
      Where wd = w["distractors"][i];
      check_keys(d[i], wd,
                 {"name", "shape", "size", "pos", "color", "pattern", "color2", "pattern_scale"});
      string(need(d[i], "name", wd), wd["name"]);
      Shape sh = shape(need(d[i], "shape", wd), wd["shape"]);
      shape_size(sh, need(d[i], "size", wd), wd["size"]);
      vec2(need(d[i], "pos", wd), wd["pos"]);
      material(d[i], wd);
    }
  }
  if (ops.contains("targets")) {
    const json& t = ops["targets"];
    check_keys(t, w["targets"], {"scale", "colors"});
    if (t.contains("scale")) {
      float sc = number(t["scale"], w["targets"]["scale"]);
      if (sc < 0.5f || sc > 1.5f) w["targets"]["scale"].fail("must be in [0.5, 1.5]");
    }
    if (t.contains("colors"))
      for (auto it = t["colors"].begin(); it != t["colors"].end(); ++it) {
        if (!catalog.count(it.key())) w["targets"]["colors"][it.key()].fail("unknown object kind");
        color(it.value(), w["targets"]["colors"][it.key()]);
      }
  }
  if (ops.contains("instructions") && string(ops["instructions"], w["instructions"]) != "unseen")
    w["instructions"].fail("the only value is \"unseen\"");
}

void SceneLibrary::Impl::load_shift(const std::filesystem::path& p) {
  json j = read_json(p);
  Where w{p.string(), ""};
  check_keys(j, w, {"shift", "description", "default", "suites"});
  ShiftDef s;
  s.file = p.string();
  s.digest = content_digest(j);
  s.name = string(need(j, "shift", w), w["shift"]);
  if (s.name.empty() || s.name.find_first_of("-+ ") != std::string::npos)
    w["shift"].fail("shift names must be non-empty and contain no '-', '+' or spaces");
  if (shifts.count(s.name)) w["shift"].fail("shift '" + s.name + "' defined twice");
  if (j.contains("description")) s.description = string(j["description"], w["description"]);
  if (j.contains("default")) {
    validate_shift_ops(j["default"], w["default"], nullptr);
    s.default_ops = j["default"];
  }
  if (j.contains("suites")) {
    for (auto it = j["suites"].begin(); it != j["suites"].end(); ++it) {
      auto su = suites.find(it.key());
      if (su == suites.end()) w["suites"][it.key()].fail("unknown suite");
      validate_shift_ops(it.value(), w["suites"][it.key()], &su->second);
      s.suite_ops[it.key()] = it.value();
    }
  }
  shifts[s.name] = std::move(s);
}

void SceneLibrary::Impl::apply_shift(Scene& s, const ShiftDef& shift, const json& ops) const {
  if (ops.is_null()) return;
  if (ops.contains("swap_fixtures"))
    for (const auto& pr : ops["swap_fixtures"]) {
      FixtureSpec* a = nullptr;
      FixtureSpec* b = nullptr;
      for (auto& f : s.fixtures) {
        if (f.name == pr[0].get<std::string>()) a = &f;
        if (f.name == pr[1].get<std::string>()) b = &f;
      }
      if (a && b) std::swap(a->pos, b->pos);
    }
  if (ops.contains("swap_objects"))
    for (const auto& pr : ops["swap_objects"]) {
      ObjectSpec* a = nullptr;
      ObjectSpec* b = nullptr;
      for (auto& o : s.objects) {
        if (o.name == pr[0].get<std::string>()) a = &o;
        if (o.name == pr[1].get<std::string>()) b = &o;
      }
      if (a && b) std::swap(a->region, b->region);
    }
  if (ops.contains("move_fixtures"))
    for (auto it = ops["move_fixtures"].begin(); it != ops["move_fixtures"].end(); ++it)
      for (auto& f : s.fixtures)
        if (f.name == it.key()) f.pos = vec2(it.value(), {shift.file, "move_fixtures"});
  if (ops.contains("offset_objects")) {
    Eigen::Vector2f d = vec2(ops["offset_objects"], {shift.file, "offset_objects"});
    for (auto& o : s.objects)
      if (o.region.support.empty()) o.region.lo += d, o.region.hi += d;
  }
  if (ops.contains("table"))
    s.env.table = material(ops["table"], {shift.file, "table"}, s.env.table);
  if (ops.contains("lighting"))
    s.env.lighting = lighting(ops["lighting"], {shift.file, "lighting"}, s.env.lighting);
  if (ops.contains("distractors"))
    for (const auto& d : ops["distractors"]) {
      Where wd{shift.file, "distractors"};
      FixtureSpec f;
      f.name = d["name"].get<std::string>();
      f.type = FixtureType::Distractor;
      f.shape = shape(d["shape"], wd);
      f.size = shape_size(f.shape, d["size"], wd);
      f.pos = vec2(d["pos"], wd);
      f.material = material(d, wd);
      s.fixtures.push_back(f);
    }
  if (ops.contains("targets")) {
    const json& t = ops["targets"];
    float scale = t.contains("scale") ? t["scale"].get<float>() : 1.f;
    for (auto& o : s.objects) {
      bool target = false;
      for (const auto& p : s.goal) target = target || p.a == o.name;
      if (!target) continue;
      o.size *= scale;
      o.mass *= scale * scale * scale;
      if (t.contains("colors") && t["colors"].contains(o.kind))
        o.material.color = color(t["colors"][o.kind], {shift.file, "targets.colors"});
    }
  }
  if (ops.contains("instructions")) s.unseen_instructions = true;
}

SceneLibrary::SceneLibrary(const std::string& directory) : impl_(std::make_unique<Impl>()) {
  namespace fs = std::filesystem;
  fs::path dir(directory);
  if (!fs::is_directory(dir)) throw std::runtime_error(directory + ": not a scene directory");
  impl_->load_catalog(dir / "catalog.json");
  std::vector<fs::path> suite_files, shift_files;
  for (const auto& e : fs::directory_iterator(dir)) {
    std::string n = e.path().filename().string();
    if (e.path().extension() != ".json") continue;
    if (n.rfind("suite_", 0) == 0) suite_files.push_back(e.path());
    if (n.rfind("shift_", 0) == 0) shift_files.push_back(e.path());
  }
  std::sort(suite_files.begin(), suite_files.end());
  std::sort(shift_files.begin(), shift_files.end());
  if (suite_files.empty()) throw std::runtime_error(directory + ": no suite_*.json files");
  for (const auto& p : suite_files) impl_->load_suite(p);
  for (const auto& p : shift_files) impl_->load_shift(p);
}

SceneLibrary::~SceneLibrary() = default;
SceneLibrary::SceneLibrary(SceneLibrary&&) noexcept = default;
SceneLibrary& SceneLibrary::operator=(SceneLibrary&&) noexcept = default;

std::vector<std::string> SceneLibrary::suites() const {
  std::vector<std::string> out;
  for (const auto& [k, v] : impl_->suites) out.push_back(k);
  return out;
}

std::vector<std::string> SceneLibrary::shifts() const {
  std::vector<std::string> out;
  for (const auto& [k, v] : impl_->shifts) out.push_back(k);
  return out;
}

int SceneLibrary::num_tasks(const std::string& suite) const {
  auto it = impl_->suites.find(parse_suite_name(suite).base);
  if (it == impl_->suites.end()) throw std::invalid_argument("unknown suite '" + suite + "'");
  return static_cast<int>(it->second.tasks.size());
}

std::string SceneLibrary::digest(const std::string& suite_name) const {
  const SuiteName sn = parse_suite_name(suite_name);
  const auto it = impl_->suites.find(sn.base);
  if (it == impl_->suites.end()) throw std::invalid_argument("unknown suite '" + sn.base + "'");
  json parts = json::array({impl_->catalog_digest, it->second.digest});
  for (const auto& name : sn.shifts) {
    const auto sh = impl_->shifts.find(name);
    if (sh == impl_->shifts.end()) throw std::invalid_argument("unknown shift '" + name + "'");
    parts.push_back(sh->second.digest);
  }
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(content_digest(parts)));
  return hex;
}

Scene SceneLibrary::scene(const std::string& suite_name, int task) const {
  SuiteName sn = parse_suite_name(suite_name);
  auto it = impl_->suites.find(sn.base);
  if (it == impl_->suites.end()) {
    std::string known;
    for (const auto& [k, v] : impl_->suites) known += " " + k;
    throw std::invalid_argument("unknown suite '" + sn.base + "' (known:" + known + ")");
  }
  const SuiteDef& def = it->second;
  if (task < 0 || task >= static_cast<int>(def.tasks.size()))
    throw std::invalid_argument("suite '" + sn.base + "' has tasks 0.." +
                                std::to_string(def.tasks.size() - 1) + ", not " +
                                std::to_string(task));
  const TaskDef& t = def.tasks[task];
  Scene s;
  s.suite = sn.base;
  s.shifts = sn.shifts;
  s.suite_name = suite_name;
  s.task_index = task;
  s.task_name = t.name;
  s.max_steps = def.max_steps;
  s.instructions = {t.instruction};
  s.fixtures = def.fixtures;
  for (auto& f : s.fixtures) {
    auto d = t.drawer_open.find(f.name);
    if (d != t.drawer_open.end()) f.drawer_open = d->second;
  }
  s.objects = def.objects;
  for (auto& o : s.objects) {
    o.region = t.placements.at(o.name);
    if (o.region.relative_to.empty() && !o.region.support.empty())
      o.region.relative_to = o.region.support;
    auto y = t.yaw.find(o.name);
    if (y != t.yaw.end()) o.yaw_range = y->second;
  }
  s.regions = def.regions;
  s.goal = t.goal;
  s.env = impl_->environment;
  for (const auto& name : sn.shifts) {
    auto sh = impl_->shifts.find(name);
    if (sh == impl_->shifts.end()) {
      std::string known;
      for (const auto& [k, v] : impl_->shifts) known += " " + k;
      throw std::invalid_argument("unknown shift '" + name + "' in suite '" + suite_name +
                                  "' (known:" + known + ")");
    }
    impl_->apply_shift(s, sh->second, sh->second.default_ops);
    auto so = sh->second.suite_ops.find(sn.base);
    if (so != sh->second.suite_ops.end()) impl_->apply_shift(s, sh->second, so->second);
  }
  if (s.unseen_instructions) s.instructions = t.unseen;
  return s;
}

}  // namespace qualm::sim
