#include "sim/expert.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <numbers>
#include <random>
#include <string>
#include <vector>

namespace qualm::sim {
namespace {

constexpr float kPi = std::numbers::pi_v<float>;
constexpr float kCarryZ = 0.2f;

float wrap(float a) {
  while (a > kPi) a -= 2.f * kPi;
  while (a <= -kPi) a += 2.f * kPi;
  return a;
}

// The yaw equivalent to `a` modulo pi closest to `current` (the gripper is symmetric).
float nearest_mod_pi(float a, float current) {
  float d = wrap(a - current);
  while (d > kPi / 2) d -= kPi;
  while (d < -kPi / 2) d += kPi;
  return wrap(current + d);
}

enum class Kind { PickPlace, OpenDrawer, CloseDrawer };

struct Stage {
  Kind kind = Kind::PickPlace;
  Predicate goal;    // what this stage achieves (checked at its end)
  int object = -1;   // PickPlace: index into Scene::objects
  int fixture = -1;  // cabinet for drawers; destination fixture for PickPlace (or -1)
};

}  // namespace

struct Expert::Impl {
  std::mt19937_64 rng;
  std::normal_distribution<float> normal{0.f, 1.f};
  ExpertConfig config;
  bool planned = false;
  std::vector<Stage> stages;
  std::size_t stage = 0;
  int phase = 0;
  int phase_steps = 0;
  int retries = 0;
  float grasp_yaw = 0.f;
  Action clean{};                   // the last action before its noise
  std::array<float, 3> waypoint{};  // the last drive() target minus the TCP, metres
  int push_left = 0;                // steps left of the current push
  Eigen::Vector2f push{0.f, 0.f};
  bool detour_drawn = false;              // this phase's detour coin has been tossed
  Eigen::Vector3f detour{0.f, 0.f, 0.f};  // executed approach target minus the true one
  bool miss_drawn = false;                // this phase's miss coin has been tossed
  Eigen::Vector3f miss{0.f, 0.f, 0.f};    // executed grasp point minus the true one

  void plan(const World& w) {
    const Scene& s = w.scene();
    auto fixture_index = [&](const std::string& n) {
      for (std::size_t i = 0; i < s.fixtures.size(); ++i)
        if (s.fixtures[i].name == n) return static_cast<int>(i);
      return -1;
    };
    auto object_index = [&](const std::string& n) {
      for (std::size_t i = 0; i < s.objects.size(); ++i)
        if (s.objects[i].name == n) return static_cast<int>(i);
      return -1;
    };
    WorldState st = w.state();
    bool opened = false;
    for (const auto& p : s.goal) {
      Stage g;
      g.goal = p;
      switch (p.type) {
        case PredicateType::DrawerOpen:
          if (opened) continue;
          g.kind = Kind::OpenDrawer;
          g.fixture = fixture_index(p.a);
          opened = true;
          break;
        case PredicateType::DrawerClosed:
          g.kind = Kind::CloseDrawer;
          g.fixture = fixture_index(p.a);
          break;
        default: {
          g.object = object_index(p.a);
          if (p.type != PredicateType::Near) g.fixture = fixture_index(p.b);
          if (p.type == PredicateType::In && s.fixtures[g.fixture].type == FixtureType::Cabinet &&
              st.drawer[g.fixture] < 0.09f && !opened) {
            Stage o;
            o.kind = Kind::OpenDrawer;
            o.fixture = g.fixture;
            o.goal = {PredicateType::DrawerOpen, p.b, ""};
            stages.push_back(o);
            opened = true;
          }
        }
      }
      stages.push_back(g);
    }
  }

  void next_phase(int p) {
    phase = p;
    phase_steps = 0;
    detour_drawn = false;
    detour.setZero();
    miss_drawn = false;
    miss.setZero();
  }

  // With probability `rate`, a horizontal offset of length lo..hi in a random direction;
  // otherwise zero. Draws the coin, then (only if it came up) the direction and length.
  Eigen::Vector3f random_xy_offset(float rate, float lo, float hi) {
    std::uniform_real_distribution<float> uni(0.f, 1.f);
    if (uni(rng) >= rate) return Eigen::Vector3f::Zero();
    const float angle = std::uniform_real_distribution<float>(-kPi, kPi)(rng);
    const float r = lo + (hi - lo) * uni(rng);
    return {r * std::cos(angle), r * std::sin(angle), 0.f};
  }

  // The offset of the executed grasp descent (zero unless this grasp misses on purpose):
  // drawn once per descent, only when misses are on (as detours).
  Eigen::Vector3f grasp_miss() {
    if (config.miss_rate <= 0.f || miss_drawn) return miss;
    miss_drawn = true;
    miss = random_xy_offset(config.miss_rate, config.miss_min, config.miss_max);
    return miss;
  }

  // The offset of the executed approach toward `target` (zero without a detour): drawn
  // once per phase, dropped once the TCP has reached the detour point, so the expert then
  // corrects to the true target (an approach phase does not end while it is set). The
  // arrival tolerance is tight (4 mm; the approach's own is 12 mm) so the arm stops the
  // detour's full distance off the target, not a detour minus a tolerance. Draws only
  // when detours are on, so detour_rate = 0 keeps the seeded noise stream (and every
  // existing dataset) bit for bit.
  Eigen::Vector3f approach_detour(const WorldState& st, const Eigen::Vector3f& target) {
    if (config.detour_rate <= 0.f) return Eigen::Vector3f::Zero();
    if (!detour_drawn) {
      detour_drawn = true;
      detour = random_xy_offset(config.detour_rate, config.detour_min, config.detour_max);
    }
    if (!detour.isZero() && reached(st, target + detour, 0.004f)) detour.setZero();
    return detour;
  }

  // Drives the TCP toward target (and yaw toward target yaw); returns the action. The
  // executed action heads for target + executed_offset (a detour or a miss); the clean
  // label and the waypoint for target itself.
  Action drive(const WorldState& st, const Eigen::Vector3f& target, float yaw, bool close,
               float speed, bool fine, const Eigen::Vector3f& executed_offset = {0.f, 0.f, 0.f}) {
    auto toward = [&](const Eigen::Vector3f& t) {
      Action a{};
      Eigen::Vector3f d = (t - st.tcp) / Control::kPositionScale;
      float n = d.norm();
      if (n > speed) d *= speed / n;
      for (int i = 0; i < 3; ++i) a[i] = d[i];
      a[5] = std::clamp(wrap(yaw - st.yaw) / Control::kYawScale, -1.f, 1.f);
      a[6] = close ? 1.f : -1.f;
      for (auto& x : a) x = std::clamp(x, -1.f, 1.f);
      return a;
    };
    clean = toward(target);
    Action a = executed_offset.isZero() ? clean : toward(target + executed_offset);
    for (int i = 0; i < 3; ++i) waypoint[i] = target[i] - st.tcp[i];
    const float sigma = fine ? config.fine_noise : config.noise;
    for (int i = 0; i < 3; ++i) a[i] += sigma * normal(rng);
    a[5] += sigma * normal(rng);
    if (fine) {
      push_left = 0;
    } else if (config.push_rate > 0.f) {
      // Drawn only when pushes are on, so push_rate = 0 keeps the seeded noise stream
      // (and every existing dataset) bit for bit.
      if (push_left == 0 &&
          std::uniform_real_distribution<float>(0.f, 1.f)(rng) < config.push_rate) {
        float angle = std::uniform_real_distribution<float>(-kPi, kPi)(rng);
        push = config.push_strength * Eigen::Vector2f(std::cos(angle), std::sin(angle));
        // Lengths 1..push_steps: displacements from a few millimetres to the full push.
        push_left = std::uniform_int_distribution<int>(1, std::max(1, config.push_steps))(rng);
      }
      if (push_left > 0) {
        // The push replaces the xy command: added to it, the deadbeat controller above
        // would cancel it within the step, leaving the arm only push*scale off its path.
        a[0] = push.x() + sigma * normal(rng);
        a[1] = push.y() + sigma * normal(rng);
        --push_left;
      }
    }
    for (auto& x : a) x = std::clamp(x, -1.f, 1.f);
    return a;
  }

  static bool reached(const WorldState& st, const Eigen::Vector3f& t, float tol) {
    return (st.tcp - t).norm() < tol;
  }

  float object_grasp_yaw(const World& w, const WorldState& st, int oi) {
    const ObjectSpec& o = w.scene().objects[oi];
    if (o.shape != Shape::Box) return nearest_mod_pi(0.f, st.yaw);
    Eigen::Vector3f ax = st.objects[oi].orientation * Eigen::Vector3f::UnitX();
    float theta = std::atan2(ax.y(), ax.x());
    float yaw = o.size.y() <= o.size.x() ? theta : theta + kPi / 2;
    return nearest_mod_pi(yaw,
                          config.canonical_grasp_yaw ? ExpertConfig::kGraspYawReference : st.yaw);
  }

  // TCP height for grasping: the object's centre, but high enough that the palm clears
  // a tall object's top and the fingertips clear its support.
  static float grasp_z(const WorldState& st, int oi) {
    const ObjectState& o = st.objects[oi];
    float top = 2.f * o.position.z() - o.bottom_z;
    return std::max({o.position.z(), top - 0.045f, o.bottom_z + 0.012f});
  }

  // Where the held object's bottom should be when it is released.
  float release_bottom(const World& w, const Stage& g) {
    if (g.goal.type == PredicateType::Near) return 0.006f;
    const FixtureSpec& f = w.scene().fixtures[g.fixture];
    switch (f.type) {
      case FixtureType::Plate:
        return w.surface_height(f.name) + 0.003f;
      case FixtureType::Bowl:
        return w.surface_height(f.name) + 0.012f;
      case FixtureType::Basket:
        return w.surface_height(f.name) + 0.015f;
      case FixtureType::Cabinet:
        return g.goal.type == PredicateType::On ? w.surface_height(f.name) + 0.008f
                                                : w.rim_height(f.name) + 0.005f;
      default:
        return 0.01f;
    }
  }

  Eigen::Vector2f destination(const World& w, const Stage& g) {
    const Scene& s = w.scene();
    if (g.goal.type == PredicateType::Near) return s.region_center(*s.region(g.goal.b));
    const FixtureSpec& f = s.fixtures[g.fixture];
    if (f.type == FixtureType::Cabinet && g.goal.type == PredicateType::On) return f.pos;
    if (f.type == FixtureType::Basket) {
      // Several objects may go into the basket: drop where nothing is yet.
      WorldState st = w.state();
      Eigen::Vector2f best = f.pos;
      float best_d = -1.f;
      for (float dy : {0.f, 0.05f, -0.05f}) {
        Eigen::Vector2f c = f.pos + Eigen::Vector2f(0.f, dy);
        float d = 1.f;
        for (std::size_t i = 0; i < st.objects.size(); ++i)
          if (static_cast<int>(i) != g.object)
            d = std::min(d, (st.objects[i].position.head<2>() - c).norm());
        if (d > best_d + 0.03f) best = c, best_d = d;
      }
      return best;
    }
    return w.drop_point(f.name);
  }

  void retry(int restart_phase = 0) {
    ++retries;
    next_phase(restart_phase);
  }

  Action pick_place(const World& w, const WorldState& st, const Stage& g) {
    const ObjectState& o = st.objects[g.object];
    const std::string& name = w.scene().objects[g.object].name;
    bool held = st.grasped == name;
    Eigen::Vector2f oxy = o.position.head<2>();
    switch (phase) {
      case 0: {  // approach above the object, open
        grasp_yaw = object_grasp_yaw(w, st, g.object);
        float hover = std::max(kCarryZ, 2.f * o.position.z() - o.bottom_z + 0.06f);
        Eigen::Vector3f t{oxy.x(), oxy.y(), hover};
        const Eigen::Vector3f detour_offset = approach_detour(st, t);
        if (detour_offset.isZero() && reached(st, t, 0.012f) &&
            std::abs(wrap(grasp_yaw - st.yaw)) < 0.06f &&
            st.finger[0] > Control::kFingerOpen - 0.002f && st.grasped.empty())
          next_phase(1);
        return drive(st, t, grasp_yaw, false, 1.f, false, detour_offset);
      }
      case 1: {  // descend (beside the object when this grasp misses on purpose)
        Eigen::Vector3f t{oxy.x(), oxy.y(), grasp_z(st, g.object)};
        const Eigen::Vector3f miss_offset = grasp_miss();
        if (reached(st, t + miss_offset, 0.005f)) next_phase(2);
        if (phase_steps > 40) retry();
        return drive(st, t, grasp_yaw, false, 0.7f, true, miss_offset);
      }
      case 2: {  // close
        Eigen::Vector3f t = st.tcp;
        // With misses on, retry as soon as the fingers have shut on nothing (without, the
        // expert waits out its 14 steps, as the shipped model's demos were recorded).
        const bool shut_on_nothing = config.miss_rate > 0.f &&
                                     st.finger[0] < Control::kFingerClosed + 0.002f &&
                                     st.finger[1] < Control::kFingerClosed + 0.002f;
        if (held)
          next_phase(3);
        else if (phase_steps > 14 || shut_on_nothing)
          retry();
        return drive(st, t, grasp_yaw, true, 0.3f, true);
      }
      case 3: {  // lift
        Eigen::Vector3f t{st.tcp.x(), st.tcp.y(), kCarryZ};
        if (!held)
          retry();
        else if (reached(st, t, 0.01f))
          next_phase(4);
        return drive(st, t, grasp_yaw, true, 0.8f, false);
      }
      case 4: {  // carry above the destination (object centre over the drop point)
        Eigen::Vector2f dest = destination(w, g);
        Eigen::Vector2f off = st.tcp.head<2>() - oxy;
        Eigen::Vector3f t{dest.x() + off.x(), dest.y() + off.y(), kCarryZ};
        const Eigen::Vector3f detour_offset = approach_detour(st, t);
        if (!held)
          retry();
        else if (detour_offset.isZero() && (oxy - dest).norm() < 0.008f &&
                 std::abs(st.tcp.z() - kCarryZ) < 0.015f)
          next_phase(5);
        return drive(st, t, grasp_yaw, true, 0.8f, false, detour_offset);
      }
      case 5: {  // descend to the release height
        Eigen::Vector2f dest = destination(w, g);
        Eigen::Vector2f off = st.tcp.head<2>() - oxy;
        float z = st.tcp.z() + (release_bottom(w, g) - o.bottom_z);
        Eigen::Vector3f t{dest.x() + off.x(), dest.y() + off.y(), z};
        if (!held)
          next_phase(6);  // released early (touched down): just open
        else if (reached(st, t, 0.005f) || phase_steps > 40)
          next_phase(6);
        return drive(st, t, grasp_yaw, true, 0.6f, true);
      }
      case 6: {  // open
        if (phase_steps >= 6) next_phase(7);
        return drive(st, st.tcp, grasp_yaw, false, 0.2f, true);
      }
      default: {  // retreat upward, then check
        Eigen::Vector3f t{st.tcp.x(), st.tcp.y(), kCarryZ};
        if (reached(st, t, 0.015f) || phase_steps > 20) {
          if (w.holds(g.goal) || o.velocity.norm() > 0.02f) {
            if (w.holds(g.goal)) ++stage, next_phase(0);
          } else {
            retry();
          }
        }
        return drive(st, t, grasp_yaw, false, 0.8f, false);
      }
    }
  }

  Action drawer(const World& w, const WorldState& st, const Stage& g, bool open) {
    const FixtureSpec& f = w.scene().fixtures[g.fixture];
    Eigen::Vector3f knob = st.knob[g.fixture];
    bool held = st.grasped == f.name;
    float yaw = nearest_mod_pi(0.f, st.yaw);
    switch (phase) {
      case 0: {
        Eigen::Vector3f t = knob + Eigen::Vector3f(0, 0, 0.09f);
        const Eigen::Vector3f detour_offset = approach_detour(st, t);
        if (detour_offset.isZero() && reached(st, t, 0.01f) &&
            std::abs(wrap(yaw - st.yaw)) < 0.05f && st.finger[0] > Control::kFingerOpen - 0.002f &&
            st.grasped.empty())
          next_phase(1);
        return drive(st, t, yaw, false, 1.f, false, detour_offset);
      }
      case 1: {
        if (reached(st, knob, 0.004f)) next_phase(2);
        if (phase_steps > 40) retry();
        return drive(st, knob, yaw, false, 0.6f, true);
      }
      case 2: {
        if (held)
          next_phase(3);
        else if (phase_steps > 14)
          retry();
        return drive(st, knob, yaw, true, 0.3f, true);
      }
      case 3: {
        float q_target = open ? Control::kDrawerMax - 0.005f : 0.f;
        float q = st.drawer[g.fixture];
        Eigen::Vector3f t = knob + Eigen::Vector3f(q_target - q, 0, 0);
        if (!held)
          retry();
        else if (open ? q > Control::kDrawerMax - 0.012f : q < 0.006f)
          next_phase(4);
        else if (phase_steps > 60)
          next_phase(4);
        return drive(st, t, yaw, true, 0.5f, true);
      }
      case 4: {
        if (phase_steps >= 5) next_phase(5);
        return drive(st, st.tcp, yaw, false, 0.2f, true);
      }
      default: {
        Eigen::Vector3f t{st.tcp.x(), st.tcp.y(), knob.z() + 0.1f};
        if (reached(st, t, 0.015f) || phase_steps > 20) {
          if (w.holds(g.goal))
            ++stage, next_phase(0);
          else
            retry();
        }
        return drive(st, t, yaw, false, 0.8f, false);
      }
    }
  }

  void take_over(const World& w) {
    plan(w);
    planned = true;
    while (stage < stages.size() && w.holds(stages[stage].goal)) ++stage;
    if (stage >= stages.size()) return;
    const Stage& g = stages[stage];
    const std::string& held = w.state().grasped;
    if (held.empty()) return;
    const std::string& target = g.kind == Kind::PickPlace ? w.scene().objects[g.object].name
                                                          : w.scene().fixtures[g.fixture].name;
    if (held == target) next_phase(3);  // lift (pick and place) or pull / push (drawers)
  }

  Action act(const World& w) {
    if (!planned) {
      plan(w);
      planned = true;
    }
    WorldState st = w.state();
    ++phase_steps;
    // Skip stages that already hold (e.g. a drawer that is already open).
    while (stage < stages.size() && phase == 0 && phase_steps <= 1 && w.holds(stages[stage].goal) &&
           stages[stage].kind != Kind::PickPlace)
      ++stage;
    // All stages done but the task is not solved (an earlier stage was undone): redo it.
    if (stage >= stages.size() && retries <= 8 && !w.success()) {
      for (std::size_t i = 0; i < stages.size(); ++i)
        if (!w.holds(stages[i].goal)) {
          stage = i;
          retry();
          break;
        }
    }
    if (stage >= stages.size() || retries > 8) {
      Eigen::Vector3f t{st.tcp.x(), st.tcp.y(), kCarryZ};
      return drive(st, t, st.yaw, false, 0.5f, false);
    }
    const Stage& g = stages[stage];
    if (std::getenv("QUALM_EXPERT_DEBUG")) {
      std::fprintf(
          stderr, "step %d stage %zu phase %d tcp %.3f %.3f %.3f yaw %.2f f %.3f %.3f grasped '%s'",
          st.step, stage, phase, st.tcp.x(), st.tcp.y(), st.tcp.z(), st.yaw, st.finger[0],
          st.finger[1], st.grasped.c_str());
      for (const auto& ob : st.objects) {
        Eigen::Vector3f zz = ob.orientation * Eigen::Vector3f::UnitZ();
        std::fprintf(stderr, " | %.3f %.3f %.3f up %.2f", ob.position.x(), ob.position.y(),
                     ob.position.z(), zz.z());
      }
      std::fprintf(stderr, "\n");
    }
    switch (g.kind) {
      case Kind::PickPlace:
        return pick_place(w, st, g);
      case Kind::OpenDrawer:
        return drawer(w, st, g, true);
      case Kind::CloseDrawer:
        return drawer(w, st, g, false);
    }
    clean = {};
    waypoint = {};
    return {};
  }
};

Expert::Expert(std::uint64_t seed, ExpertConfig config) : impl_(std::make_unique<Impl>()) {
  std::seed_seq seq{static_cast<std::uint32_t>(seed), static_cast<std::uint32_t>(seed >> 32),
                    0xe7u};
  impl_->rng.seed(seq);
  impl_->config = config;
}
Expert::~Expert() = default;
Expert::Expert(Expert&&) noexcept = default;
Expert& Expert::operator=(Expert&&) noexcept = default;

const Action& Expert::last_clean_action() const { return impl_->clean; }
const std::array<float, 3>& Expert::last_waypoint() const { return impl_->waypoint; }

Action Expert::act(const World& world) { return impl_->act(world); }
void Expert::take_over(const World& world) { impl_->take_over(world); }

}  // namespace qualm::sim
