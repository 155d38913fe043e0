// Bullet tabletop: geometry of the fixtures, the gripper, grasping and success predicates.
#include "sim/world.hpp"

#include <algorithm>
#include <cmath>
#include <memory>
#include <numbers>
#include <random>
#include <stdexcept>

#include <btBulletDynamicsCommon.h>

namespace qualm::sim {
namespace {

constexpr float kPi = std::numbers::pi_v<float>;
constexpr float kDt = 1.f / Control::kPhysicsHz;

// Gripper geometry, in the gripper frame (origin at the TCP, z up, fingers along y).
const Eigen::Vector3f kPalmHalf{0.015f, 0.055f, 0.01f};
const Eigen::Vector3f kPalmOffset{0.f, 0.f, 0.06f};
const Eigen::Vector3f kFingerHalf{0.008f, 0.006f, 0.03f};
constexpr float kFingerCentreZ = 0.02f;  // fingers span z in [-0.01, 0.05]

// Cabinet (fixture frame: x toward the front/camera) and its drawer (drawer body frame).
constexpr float kCabinetTop = 0.12f;
const Eigen::Vector3f kCabinetHalf{0.08f, 0.11f, 0.06f};
const Eigen::Vector3f kKnobOffset{0.095f, 0.f, 0.055f};
constexpr float kDrawerFloorTop = 0.022f;
constexpr float kDrawerRim = 0.085f;
const Eigen::Vector2f kDrawerInnerLo{-0.062f, -0.087f}, kDrawerInnerHi{0.07f, 0.087f};
// Plate, bowl, basket.
constexpr float kPlateRadius = 0.075f, kPlateTop = 0.012f;
constexpr float kBowlInner = 0.057f, kBowlFloor = 0.008f, kBowlRim = 0.045f;
const Eigen::Vector2f kBasketInner{0.072f, 0.092f};
constexpr float kBasketFloor = 0.006f, kBasketRim = 0.05f;

// Workspace limits for the TCP.
const Eigen::Vector3f kWorkLo{-0.32f, -0.42f, 0.012f}, kWorkHi{0.32f, 0.42f, 0.32f};
const Eigen::Vector3f kTcpStart{-0.02f, 0.f, 0.24f};

float wrap_angle(float a) {
  while (a > kPi) a -= 2.f * kPi;
  while (a <= -kPi) a += 2.f * kPi;
  return a;
}

btVector3 bt(const Eigen::Vector3f& v) { return {v.x(), v.y(), v.z()}; }
Eigen::Vector3f eig(const btVector3& v) {
  return {static_cast<float>(v.x()), static_cast<float>(v.y()), static_cast<float>(v.z())};
}
btTransform bt(const Eigen::Isometry3f& t) {
  Eigen::Quaternionf q(t.rotation());
  return btTransform(btQuaternion(q.x(), q.y(), q.z(), q.w()),
                     bt(Eigen::Vector3f(t.translation())));
}
Eigen::Isometry3f eig(const btTransform& t) {
  btQuaternion q = t.getRotation();
  Eigen::Isometry3f out = Eigen::Isometry3f::Identity();
  out.linear() = Eigen::Quaternionf(static_cast<float>(q.w()), static_cast<float>(q.x()),
                                    static_cast<float>(q.y()), static_cast<float>(q.z()))
                     .normalized()
                     .toRotationMatrix();
  out.translation() = eig(t.getOrigin());
  return out;
}
Eigen::Isometry3f at(const Eigen::Vector3f& p, float yaw = 0.f) {
  Eigen::Isometry3f t = Eigen::Isometry3f::Identity();
  t.linear() = Eigen::AngleAxisf(yaw, Eigen::Vector3f::UnitZ()).toRotationMatrix();
  t.translation() = p;
  return t;
}

struct Part {
  Shape shape = Shape::Box;
  Eigen::Vector3f size;
  Eigen::Isometry3f local = Eigen::Isometry3f::Identity();
  Material material;
  bool drawn = true;  // false: collision only
};

Part box(const Eigen::Vector3f& half, const Eigen::Vector3f& centre, const Material& m) {
  return {Shape::Box, half, at(centre), m};
}

// Height of an object's centre above its support when upright.
float half_height(Shape s, const Eigen::Vector3f& size) {
  switch (s) {
    case Shape::Box:
      return size.z();
    case Shape::Sphere:
      return size.x();
    case Shape::Cylinder:
      return size.y();
    case Shape::Capsule:
      return size.y() + size.x();
  }
  return size.z();
}

float footprint_radius(Shape s, const Eigen::Vector3f& size) {
  return s == Shape::Box ? std::hypot(size.x(), size.y()) : size.x();
}

btCollisionShape* make_primitive(Shape s, const Eigen::Vector3f& size) {
  btCollisionShape* out = nullptr;
  switch (s) {
    case Shape::Box:
      out = new btBoxShape(bt(size));
      break;
    case Shape::Sphere:
      return new btSphereShape(size.x());
    case Shape::Cylinder:
      out = new btCylinderShapeZ(btVector3(size.x(), size.x(), size.y()));
      break;
    case Shape::Capsule:
      return new btCapsuleShapeZ(size.x(), 2.f * size.y());
  }
  out->setMargin(0.001f);
  return out;
}

Material solid(float r, float g, float b) {
  Material m;
  m.color = {r, g, b};
  return m;
}

}  // namespace

struct World::Impl {
  Scene scene;
  std::unique_ptr<btDefaultCollisionConfiguration> config;
  std::unique_ptr<btCollisionDispatcher> dispatcher;
  std::unique_ptr<btDbvtBroadphase> broadphase;
  std::unique_ptr<btSequentialImpulseConstraintSolver> solver;
  std::unique_ptr<btDiscreteDynamicsWorld> world;

  struct Body {
    btRigidBody* rb = nullptr;
    std::vector<Part> parts;   // collision + visual
    std::vector<Part> visual;  // visual only
    std::vector<std::unique_ptr<btCollisionShape>> shapes;
  };
  std::vector<std::unique_ptr<Body>> bodies;
  Body* palm = nullptr;
  std::array<Body*, 2> fingers{};
  std::vector<Body*> objects;  // Scene::objects order
  std::vector<Body*> drawers;  // per fixture (nullptr if not a cabinet)
  std::vector<Body*> fixture_bodies;

  // Gripper state.
  Eigen::Vector3f tcp = kTcpStart;
  float yaw = 0.f;
  std::array<float, 2> finger{Control::kFingerOpen, Control::kFingerOpen};
  std::array<btRigidBody*, 2> touching{};
  bool closing = false;
  int step_count = 0;

  // Grasp helper.
  std::unique_ptr<btFixedConstraint> grasp;
  int grasped_object = -1;             // index into objects
  int grasped_drawer = -1;             // index into fixtures
  Eigen::Vector3f grasp_rel{0, 0, 0};  // object (or knob) position in the gripper frame

  ~Impl() {
    if (grasp) world->removeConstraint(grasp.get());
    for (auto& b : bodies) {
      world->removeRigidBody(b->rb);
      delete b->rb;
    }
  }

  Eigen::Isometry3f gripper_pose() const { return at(tcp, yaw); }

  Body* add_body(std::vector<Part> parts, const Eigen::Isometry3f& pose, float mass, bool kinematic,
                 float friction) {
    auto b = std::make_unique<Body>();
    b->parts = std::move(parts);
    btCollisionShape* shape = nullptr;
    if (b->parts.size() == 1 && b->parts[0].local.isApprox(Eigen::Isometry3f::Identity())) {
      shape = make_primitive(b->parts[0].shape, b->parts[0].size);
      b->shapes.emplace_back(shape);
    } else {
      auto* compound = new btCompoundShape(false, static_cast<int>(b->parts.size()));
      b->shapes.emplace_back(compound);
      for (const auto& p : b->parts) {
        btCollisionShape* child = make_primitive(p.shape, p.size);
        b->shapes.emplace_back(child);
        compound->addChildShape(bt(p.local), child);
      }
      shape = compound;
    }
    btVector3 inertia(0, 0, 0);
    if (mass > 0.f) shape->calculateLocalInertia(mass, inertia);
    btRigidBody::btRigidBodyConstructionInfo ci(mass, nullptr, shape, inertia);
    ci.m_startWorldTransform = bt(pose);
    ci.m_friction = friction;
    ci.m_restitution = 0.f;
    ci.m_linearDamping = 0.05f;
    ci.m_angularDamping = 0.1f;
    b->rb = new btRigidBody(ci);
    if (kinematic)
      b->rb->setCollisionFlags(b->rb->getCollisionFlags() | btCollisionObject::CF_KINEMATIC_OBJECT);
    b->rb->setActivationState(DISABLE_DEACTIVATION);
    world->addRigidBody(b->rb);
    bodies.push_back(std::move(b));
    return bodies.back().get();
  }

  void build_fixture(const FixtureSpec& f, std::size_t index) {
    Eigen::Isometry3f pose = at({f.pos.x(), f.pos.y(), 0.f});
    const Material& m = f.material;
    std::vector<Part> parts, visual;
    switch (f.type) {
      // Round bottoms collide as two crossed boxes (an octagon): Bullet's cylinder-on-
      // cylinder contacts rock and topple standing cans; the cylinder is drawn.
      case FixtureType::Plate:
        visual.push_back(
            {Shape::Cylinder, {kPlateRadius, kPlateTop / 2, 0}, at({0, 0, kPlateTop / 2}), m});
        parts.push_back(
            {Shape::Box, {0.062f, 0.062f, kPlateTop / 2}, at({0, 0, kPlateTop / 2}), m, false});
        parts.push_back({Shape::Box,
                         {0.062f, 0.062f, kPlateTop / 2},
                         at({0, 0, kPlateTop / 2}, kPi / 4),
                         m,
                         false});
        break;
      case FixtureType::Bowl: {
        visual.push_back({Shape::Cylinder,
                          {kBowlInner + 0.002f, kBowlFloor / 2, 0},
                          at({0, 0, kBowlFloor / 2}),
                          m});
        parts.push_back(
            {Shape::Box, {0.05f, 0.05f, kBowlFloor / 2}, at({0, 0, kBowlFloor / 2}), m, false});
        parts.push_back({Shape::Box,
                         {0.05f, 0.05f, kBowlFloor / 2},
                         at({0, 0, kBowlFloor / 2}, kPi / 4),
                         m,
                         false});
        for (int k = 0; k < 12; ++k) {
          float a = 2.f * kPi * k / 12.f;
          Eigen::Vector3f c{(kBowlInner + 0.004f) * std::cos(a),
                            (kBowlInner + 0.004f) * std::sin(a), kBowlRim / 2};
          parts.push_back({Shape::Box, {0.004f, 0.0165f, kBowlRim / 2}, at(c, a), m});
        }
        break;
      }
      case FixtureType::Basket: {
        float hx = kBasketInner.x() + 0.004f, hy = kBasketInner.y() + 0.004f;
        parts.push_back(box({hx, hy, kBasketFloor / 2}, {0, 0, kBasketFloor / 2}, m));
        parts.push_back(box({0.004f, hy, kBasketRim / 2}, {hx, 0, kBasketRim / 2}, m));
        parts.push_back(box({0.004f, hy, kBasketRim / 2}, {-hx, 0, kBasketRim / 2}, m));
        parts.push_back(box({hx, 0.004f, kBasketRim / 2}, {0, hy, kBasketRim / 2}, m));
        parts.push_back(box({hx, 0.004f, kBasketRim / 2}, {0, -hy, kBasketRim / 2}, m));
        break;
      }
      case FixtureType::Cabinet: {
        const Eigen::Vector3f& h = kCabinetHalf;
        parts.push_back(box({h.x(), h.y(), 0.006f}, {0, 0, 0.006f}, m));
        parts.push_back(box({h.x(), h.y(), 0.0125f}, {0, 0, 0.1075f}, m));
        parts.push_back(box({h.x(), 0.005f, 0.0445f}, {0, h.y() - 0.005f, 0.0505f}, m));
        parts.push_back(box({h.x(), 0.005f, 0.0445f}, {0, -h.y() + 0.005f, 0.0505f}, m));
        parts.push_back(box({0.005f, h.y() - 0.01f, 0.0445f}, {-h.x() + 0.005f, 0, 0.0505f}, m));
        break;
      }
      case FixtureType::Distractor: {
        float hz = half_height(f.shape, f.size);
        parts.push_back({f.shape, f.size, at({0, 0, hz}), m});
        break;
      }
    }
    Body* body = add_body(std::move(parts), pose, 0.f, false, 0.7f);
    body->visual = std::move(visual);
    fixture_bodies[index] = body;
    if (f.type != FixtureType::Cabinet) return;

    // The drawer: a dynamic body that can only translate along world x (the cabinet faces
    // +x), with no gravity; it is clamped to [0, kDrawerMax] after every physics step.
    Material wood = m;
    wood.color = m.color * 1.25f;
    wood.color = wood.color.cwiseMin(1.f);
    Material knob = solid(0.82f, 0.82f, 0.86f);
    std::vector<Part> dp;
    dp.push_back(box({0.07f, 0.095f, 0.004f}, {0, 0, 0.018f}, wood));
    dp.push_back(box({0.07f, 0.004f, 0.0315f}, {0, 0.091f, 0.0535f}, wood));
    dp.push_back(box({0.07f, 0.004f, 0.0315f}, {0, -0.091f, 0.0535f}, wood));
    dp.push_back(box({0.004f, 0.087f, 0.0315f}, {-0.066f, 0, 0.0535f}, wood));
    dp.push_back(box({0.005f, 0.1f, 0.039f}, {0.075f, 0, 0.053f}, wood));
    dp.push_back(box({0.015f, 0.013f, 0.012f}, kKnobOffset, knob));
    Body* d =
        add_body(std::move(dp), at({f.pos.x() + f.drawer_open, f.pos.y(), 0.f}), 2.f, false, 0.7f);
    d->rb->setLinearFactor(btVector3(1, 0, 0));
    d->rb->setAngularFactor(btVector3(0, 0, 0));
    d->rb->setGravity(btVector3(0, 0, 0));
    d->rb->setDamping(0.9f, 0.9f);
    d->rb->setIgnoreCollisionCheck(body->rb, true);
    drawers[index] = d;
  }

  void build(std::uint64_t seed) {
    config = std::make_unique<btDefaultCollisionConfiguration>();
    dispatcher = std::make_unique<btCollisionDispatcher>(config.get());
    broadphase = std::make_unique<btDbvtBroadphase>();
    solver = std::make_unique<btSequentialImpulseConstraintSolver>();
    world = std::make_unique<btDiscreteDynamicsWorld>(dispatcher.get(), broadphase.get(),
                                                      solver.get(), config.get());
    world->setGravity(btVector3(0, 0, -9.81f));

    add_body({box({0.33f, 0.45f, 0.02f}, {0, 0, -0.02f}, scene.env.table)},
             Eigen::Isometry3f::Identity(), 0.f, false, 0.6f);
    // An undrawn floor 0.75 m below the table catches whatever falls off it.
    Part floor = box({2.f, 2.f, 0.05f}, {0, 0, -0.8f}, scene.env.table);
    floor.drawn = false;
    add_body({floor}, Eigen::Isometry3f::Identity(), 0.f, false, 0.6f);
    fixture_bodies.assign(scene.fixtures.size(), nullptr);
    drawers.assign(scene.fixtures.size(), nullptr);
    for (std::size_t i = 0; i < scene.fixtures.size(); ++i) build_fixture(scene.fixtures[i], i);

    // Objects: sample positions in their regions, rejecting overlaps.
    std::seed_seq seq{static_cast<std::uint32_t>(seed), static_cast<std::uint32_t>(seed >> 32),
                      static_cast<std::uint32_t>(scene.task_index), 0x51u};
    std::mt19937_64 rng(seq);
    std::uniform_real_distribution<float> uni(0.f, 1.f);
    struct Placed {
      Eigen::Vector2f xy;
      float r;
      std::string support;
    };
    std::vector<Placed> placed;
    for (const auto& o : scene.objects) {
      Eigen::Vector2f base = Eigen::Vector2f::Zero();
      if (!o.region.relative_to.empty()) base = scene.fixture(o.region.relative_to)->pos;
      float r = footprint_radius(o.shape, o.size);
      Eigen::Vector2f xy;
      float yaw_o = 0.f;
      for (int attempt = 0; attempt < 200; ++attempt) {
        xy = base + o.region.lo +
             (o.region.hi - o.region.lo).cwiseProduct(Eigen::Vector2f(uni(rng), uni(rng)));
        yaw_o = o.yaw_range[0] + (o.yaw_range[1] - o.yaw_range[0]) * uni(rng);
        bool ok = true;
        for (const auto& p : placed)
          if (p.support == o.region.support && (p.xy - xy).norm() < p.r + r + 0.012f) ok = false;
        if (ok) break;
      }
      placed.push_back({xy, r, o.region.support});
      float z = (o.region.support.empty() ? 0.f : surface_height(o.region.support)) +
                half_height(o.shape, o.size) + 0.001f;
      Body* b = add_body({Part{o.shape, o.size, Eigen::Isometry3f::Identity(), o.material}},
                         at({xy.x(), xy.y(), z}, yaw_o), o.mass, false, 0.9f);
      b->rb->setDamping(0.05f, 0.3f);
      b->rb->setSpinningFriction(0.001f);
      if (o.shape == Shape::Sphere) {
        b->rb->setRollingFriction(0.002f);
        b->rb->setSpinningFriction(0.002f);
        b->rb->setDamping(0.1f, 0.6f);
      }
      objects.push_back(b);
    }

    // Gripper: kinematic palm and fingers.
    Material dark = solid(0.42f, 0.45f, 0.52f), light = solid(0.70f, 0.70f, 0.74f);
    palm =
        add_body({box(kPalmHalf, {0, 0, 0}, dark)}, Eigen::Isometry3f::Identity(), 0.f, true, 1.f);
    palm->visual.push_back({Shape::Cylinder, {0.018f, 0.04f, 0}, at({0, 0, 0.05f}), dark});
    for (int i = 0; i < 2; ++i)
      fingers[i] = add_body({box(kFingerHalf, {0, 0, 0}, light)}, Eigen::Isometry3f::Identity(),
                            0.f, true, 1.5f);
    set_gripper_transforms(tcp, yaw);
    // Settle objects on their supports for a few physics steps (deterministic).
    for (int k = 0; k < 24; ++k) physics_step();
  }

  void set_gripper_transforms(const Eigen::Vector3f& p, float y) {
    Eigen::Isometry3f g = at(p, y);
    palm->rb->setWorldTransform(bt(g * at(kPalmOffset)));
    for (int i = 0; i < 2; ++i) {
      float sign = i == 0 ? 1.f : -1.f;
      fingers[i]->rb->setWorldTransform(
          bt(g * at({0, sign * (finger[i] + kFingerHalf.y()), kFingerCentreZ})));
    }
  }

  float drawer_opening(std::size_t i) const {
    if (!drawers[i]) return 0.f;
    return static_cast<float>(drawers[i]->rb->getWorldTransform().getOrigin().x()) -
           scene.fixtures[i].pos.x();
  }

  Eigen::Vector3f knob_position(std::size_t i) const {
    return eig(drawers[i]->rb->getWorldTransform().getOrigin()) + kKnobOffset;
  }

  // Switches collisions between the fingers and an object on or off (and drops cached
  // contacts, which would otherwise keep pushing).
  void set_finger_collisions(btRigidBody* rb, bool enabled) {
    for (Body* f : fingers) {
      rb->setIgnoreCollisionCheck(f->rb, !enabled);
      f->rb->setIgnoreCollisionCheck(rb, !enabled);
    }
    world->getBroadphase()->getOverlappingPairCache()->cleanProxyFromPairs(
        rb->getBroadphaseHandle(), dispatcher.get());
  }

  // A released object collides with the fingers again once they have opened past it
  // (re-enabling at once would kick it out of the fingers).
  btRigidBody* released = nullptr;
  std::array<float, 2> released_at{};

  // opening: the gripper was commanded open (finger contacts come back once the fingers
  // have opened past the object); otherwise the grasp broke or slipped while closing, and the
  // fingers touch the object again at once (they keep closing on it).
  void release(bool opening) {
    if (grasp) {
      world->removeConstraint(grasp.get());
      if (released) set_finger_collisions(released, true);
      released = nullptr;
      if (opening) {
        released = objects[grasped_object]->rb;
        released_at = finger;
      } else {
        set_finger_collisions(objects[grasped_object]->rb, true);
      }
    }
    grasp.reset();
    grasped_object = -1;
    grasped_drawer = -1;
  }

  int object_index(const btRigidBody* rb) const {
    for (std::size_t i = 0; i < objects.size(); ++i)
      if (objects[i]->rb == rb) return static_cast<int>(i);
    return -1;
  }
  int drawer_index(const btRigidBody* rb) const {
    for (std::size_t i = 0; i < drawers.size(); ++i)
      if (drawers[i] && drawers[i]->rb == rb) return static_cast<int>(i);
    return -1;
  }

  void update_contacts() {
    touching = {nullptr, nullptr};
    int n = dispatcher->getNumManifolds();
    for (int m = 0; m < n; ++m) {
      btPersistentManifold* man = dispatcher->getManifoldByIndexInternal(m);
      const btCollisionObject* a = man->getBody0();
      const btCollisionObject* b = man->getBody1();
      for (int i = 0; i < 2; ++i) {
        const btCollisionObject* other = nullptr;
        if (a == fingers[i]->rb) other = b;
        if (b == fingers[i]->rb) other = a;
        if (!other || other->isStaticOrKinematicObject()) continue;
        for (int c = 0; c < man->getNumContacts(); ++c)
          if (man->getContactPoint(c).getDistance() < 0.002f) {
            touching[i] = const_cast<btRigidBody*>(btRigidBody::upcast(other));
            break;
          }
      }
    }
  }

  void physics_step() {
    world->stepSimulation(kDt, 0, kDt);
    for (std::size_t i = 0; i < drawers.size(); ++i) {
      if (!drawers[i]) continue;
      btRigidBody* rb = drawers[i]->rb;
      float q = drawer_opening(i);
      if (q < 0.f || q > Control::kDrawerMax) {
        btTransform t = rb->getWorldTransform();
        t.getOrigin().setX(scene.fixtures[i].pos.x() + std::clamp(q, 0.f, Control::kDrawerMax));
        rb->setWorldTransform(t);
        rb->setLinearVelocity(btVector3(0, 0, 0));
      }
    }
  }

  void control_step(const Action& raw) {
    Action a;
    for (int i = 0; i < 7; ++i) a[i] = std::clamp(std::isfinite(raw[i]) ? raw[i] : 0.f, -1.f, 1.f);
    closing = a[6] > 0.f;
    if (!closing && (grasp || grasped_drawer >= 0)) release(true);
    Eigen::Vector3f start = tcp;
    Eigen::Vector3f target = (tcp + Control::kPositionScale * Eigen::Vector3f(a[0], a[1], a[2]))
                                 .cwiseMax(kWorkLo)
                                 .cwiseMin(kWorkHi);
    float yaw0 = yaw, dyaw = Control::kYawScale * a[5];
    for (int k = 1; k <= Control::kSubsteps; ++k) {
      float f = static_cast<float>(k) / Control::kSubsteps;
      Eigen::Vector3f prev = tcp;
      tcp = start + f * (target - start);
      yaw = wrap_angle(yaw0 + f * dyaw);
      for (int i = 0; i < 2; ++i) {
        if (closing) {
          // While an object is held its finger contacts are switched off: hold the fingers.
          if (!touching[i] && !grasp)
            finger[i] = std::max(Control::kFingerClosed, finger[i] - Control::kFingerSpeed * kDt);
        } else {
          finger[i] = std::min(Control::kFingerOpen, finger[i] + Control::kFingerSpeed * kDt);
        }
      }
      set_gripper_transforms(tcp, yaw);
      if (grasped_drawer >= 0) {
        float vx = (tcp.x() - prev.x()) / kDt;
        drawers[grasped_drawer]->rb->setLinearVelocity(btVector3(vx, 0, 0));
      }
      if (released && finger[0] > released_at[0] + 0.008f && finger[1] > released_at[1] + 0.008f) {
        set_finger_collisions(released, true);
        released = nullptr;
      }
      physics_step();
      update_contacts();
      update_grasp();
    }
    ++step_count;
  }

  void update_grasp() {
    Eigen::Isometry3f g = gripper_pose();
    if (grasp) {
      Eigen::Vector3f expect = g * grasp_rel;
      Eigen::Vector3f actual = eig(objects[grasped_object]->rb->getWorldTransform().getOrigin());
      if (!grasp->isEnabled() || (expect - actual).norm() > 0.02f) release(false);
    } else if (grasped_drawer >= 0) {
      Eigen::Vector3f expect = g * grasp_rel;
      if ((expect - knob_position(grasped_drawer)).norm() > 0.02f) release(false);
    }
    if (!closing || grasp || grasped_drawer >= 0) return;
    if (!touching[0] || touching[0] != touching[1]) return;
    btRigidBody* rb = touching[0];
    int oi = object_index(rb), di = drawer_index(rb);
    if (oi >= 0) {
      btTransform palm_tf = palm->rb->getWorldTransform();
      btTransform frame_b = rb->getWorldTransform().inverse() * palm_tf;
      grasp =
          std::make_unique<btFixedConstraint>(*palm->rb, *rb, btTransform::getIdentity(), frame_b);
      grasp->setBreakingImpulseThreshold(
          0.12f * std::max(1.f, static_cast<float>(1.f / rb->getInvMass()) / 0.1f));
      world->addConstraint(grasp.get(), true);
      if (released && released != rb) set_finger_collisions(released, true);
      released = nullptr;
      set_finger_collisions(rb, false);
      grasped_object = oi;
      grasp_rel = g.inverse() * eig(rb->getWorldTransform().getOrigin());
    } else if (di >= 0) {
      grasped_drawer = di;
      grasp_rel = g.inverse() * knob_position(di);
    }
  }

  ObjectState object_state(std::size_t i) const {
    const btRigidBody* rb = objects[i]->rb;
    ObjectState s;
    s.name = scene.objects[i].name;
    s.position = eig(rb->getWorldTransform().getOrigin());
    btQuaternion q = rb->getWorldTransform().getRotation();
    s.orientation = Eigen::Quaternionf(static_cast<float>(q.w()), static_cast<float>(q.x()),
                                       static_cast<float>(q.y()), static_cast<float>(q.z()));
    s.velocity = eig(rb->getLinearVelocity());
    btVector3 lo, hi;
    rb->getAabb(lo, hi);
    s.bottom_z = static_cast<float>(lo.z());
    return s;
  }

  int fixture_index(const std::string& name) const {
    for (std::size_t i = 0; i < scene.fixtures.size(); ++i)
      if (scene.fixtures[i].name == name) return static_cast<int>(i);
    return -1;
  }
  int scene_object_index(const std::string& name) const {
    for (std::size_t i = 0; i < scene.objects.size(); ++i)
      if (scene.objects[i].name == name) return static_cast<int>(i);
    return -1;
  }

  float surface_height(const std::string& fixture) const {
    int i = fixture_index(fixture);
    if (i < 0) return 0.f;
    switch (scene.fixtures[i].type) {
      case FixtureType::Plate:
        return kPlateTop;
      case FixtureType::Bowl:
        return kBowlFloor;
      case FixtureType::Basket:
        return kBasketFloor;
      case FixtureType::Cabinet:
        return kCabinetTop;
      case FixtureType::Distractor:
        return 2.f * half_height(scene.fixtures[i].shape, scene.fixtures[i].size);
    }
    return 0.f;
  }

  bool holds(const Predicate& p) const {
    if (p.type == PredicateType::DrawerOpen || p.type == PredicateType::DrawerClosed) {
      int f = fixture_index(p.a);
      if (f < 0) return false;
      float q = drawer_opening(f);
      return p.type == PredicateType::DrawerOpen ? q > 0.09f : q < 0.015f;
    }
    int oi = scene_object_index(p.a);
    if (oi < 0 || oi == grasped_object) return false;
    ObjectState o = object_state(oi);
    if (o.velocity.norm() > 0.1f) return false;
    if (p.type == PredicateType::Near) {
      const NamedRegion* r = scene.region(p.b);
      if (!r) return false;
      Eigen::Vector2f d = o.position.head<2>() - scene.region_center(*r);
      return std::abs(d.x()) <= r->half.x() && std::abs(d.y()) <= r->half.y() && o.bottom_z < 0.02f;
    }
    int fi = fixture_index(p.b);
    if (fi < 0) return false;
    const FixtureSpec& f = scene.fixtures[fi];
    Eigen::Vector2f d = o.position.head<2>() - f.pos;
    if (p.type == PredicateType::On) {
      if (f.type == FixtureType::Plate)
        return d.norm() < kPlateRadius - 0.005f && o.bottom_z > kPlateTop - 0.01f &&
               o.bottom_z < kPlateTop + 0.02f;
      if (f.type == FixtureType::Cabinet)
        return std::abs(d.x()) < kCabinetHalf.x() && std::abs(d.y()) < kCabinetHalf.y() &&
               o.bottom_z > kCabinetTop - 0.01f && o.bottom_z < kCabinetTop + 0.02f;
      return false;
    }
    // In.
    switch (f.type) {
      case FixtureType::Bowl:
        return d.norm() < kBowlInner && o.position.z() < kBowlRim + 0.02f && o.bottom_z > -0.005f;
      case FixtureType::Basket:
        return std::abs(d.x()) < kBasketInner.x() && std::abs(d.y()) < kBasketInner.y() &&
               o.position.z() < kBasketRim + 0.02f && o.bottom_z > -0.005f;
      case FixtureType::Cabinet: {
        Eigen::Vector3f dl = o.position - eig(drawers[fi]->rb->getWorldTransform().getOrigin());
        return dl.x() > kDrawerInnerLo.x() && dl.x() < kDrawerInnerHi.x() &&
               dl.y() > kDrawerInnerLo.y() && dl.y() < kDrawerInnerHi.y() &&
               o.bottom_z > kDrawerFloorTop - 0.01f && o.bottom_z < kDrawerFloorTop + 0.03f;
      }
      default:
        return false;
    }
  }
};

World::World(const Scene& scene, std::uint64_t seed) : impl_(std::make_unique<Impl>()) {
  impl_->scene = scene;
  impl_->build(seed);
}
World::~World() = default;

void World::step(const Action& action) { impl_->control_step(action); }
const Scene& World::scene() const { return impl_->scene; }

WorldState World::state() const {
  WorldState s;
  s.step = impl_->step_count;
  s.tcp = impl_->tcp;
  s.yaw = impl_->yaw;
  s.finger = impl_->finger;
  if (impl_->grasped_object >= 0) s.grasped = impl_->scene.objects[impl_->grasped_object].name;
  if (impl_->grasped_drawer >= 0) s.grasped = impl_->scene.fixtures[impl_->grasped_drawer].name;
  for (std::size_t i = 0; i < impl_->objects.size(); ++i)
    s.objects.push_back(impl_->object_state(i));
  for (std::size_t i = 0; i < impl_->scene.fixtures.size(); ++i) {
    s.drawer.push_back(impl_->drawer_opening(i));
    s.knob.push_back(impl_->drawers[i] ? impl_->knob_position(i) : Eigen::Vector3f::Zero());
  }
  return s;
}

std::array<float, 8> World::proprio() const {
  const auto& m = *impl_;
  return {m.tcp.x(), m.tcp.y(), m.tcp.z(), 0.f, 0.f, m.yaw, m.finger[0], m.finger[1]};
}

bool World::holds(const Predicate& p) const { return impl_->holds(p); }
bool World::success() const {
  for (const auto& p : impl_->scene.goal)
    if (!impl_->holds(p)) return false;
  return true;
}

void World::render_items(std::vector<RenderItem>& out) const {
  out.clear();
  for (const auto& b : impl_->bodies) {
    Eigen::Isometry3f tf = eig(b->rb->getWorldTransform());
    for (const auto* list : {&b->parts, &b->visual})
      for (const auto& p : *list)
        if (p.drawn) out.push_back({p.shape, p.size, tf * p.local, p.material});
  }
}

Camera World::agentview_camera(int width, int height) const {
  Camera c;
  c.eye = {0.52f, 0.f, 0.50f};
  c.target = {-0.04f, 0.f, 0.f};
  c.up = {0.f, 0.f, 1.f};
  c.fov_y_deg = 50.f;
  c.width = width;
  c.height = height;
  return c;
}

Camera World::wrist_camera(int width, int height) const {
  Eigen::Isometry3f g = impl_->gripper_pose();
  Camera c;
  c.eye = g * Eigen::Vector3f(0.05f, 0.f, 0.075f);
  c.target = g * Eigen::Vector3f(-0.005f, 0.f, -0.04f);
  c.up = g.linear() * Eigen::Vector3f(-1.f, 0.f, 0.f);
  c.fov_y_deg = 80.f;
  c.width = width;
  c.height = height;
  return c;
}

float World::surface_height(const std::string& fixture) const {
  return impl_->surface_height(fixture);
}

float World::rim_height(const std::string& fixture) const {
  int i = impl_->fixture_index(fixture);
  if (i < 0) return 0.f;
  switch (impl_->scene.fixtures[i].type) {
    case FixtureType::Plate:
      return kPlateTop;
    case FixtureType::Bowl:
      return kBowlRim;
    case FixtureType::Basket:
      return kBasketRim;
    case FixtureType::Cabinet:
      return kDrawerRim;
    default:
      return surface_height(fixture);
  }
}

Eigen::Vector2f World::drop_point(const std::string& fixture) const {
  int i = impl_->fixture_index(fixture);
  if (i < 0) return Eigen::Vector2f::Zero();
  const FixtureSpec& f = impl_->scene.fixtures[i];
  if (f.type == FixtureType::Cabinet && impl_->drawers[i]) {
    Eigen::Vector3f o = eig(impl_->drawers[i]->rb->getWorldTransform().getOrigin());
    // Middle of the part of the drawer that sticks out of the cabinet.
    float front = f.pos.x() + kCabinetHalf.x();
    float inner_front = o.x() + kDrawerInnerHi.x();
    return {0.5f * (std::max(front, o.x() + kDrawerInnerLo.x()) + inner_front) - 0.005f, o.y()};
  }
  return f.pos;
}

}  // namespace qualm::sim
