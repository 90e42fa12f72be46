// The cpu backend's physics as an XLA FFI custom call: C MuJoCo steps every simulation of a
// generation inside the one XLA program that also runs the rules, so a control step costs no
// Python and no jitted call of its own (shaper/sim/native.py builds and loads this file).
//
// A context holds one mjData per simulation and the scene's model with each shape in play (a
// relaunch picks one; they differ only in the polygon's rows of shaper/scene.py's
// SHAPE_GEOM_FIELDS and SHAPE_DOF_FIELDS). One call of
// `shaper_step` does, for every simulation, what shaper/sim/cpu.py's Batch loop does between
// two calls of the rules: write the rules' packed output back (commands, revival, relaunch, the
// polygon's drag), run the physics substeps, and return each simulation's state row (the
// fields of native.py's STATE_FIELDS) as float32.
// Simulations are independent, so threads take them in any order: results do not depend on
// the thread count.

#include <mujoco/mujoco.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <exception>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Where the fields of one simulation's row of the rules' packed output are: native.py
// compiles this file with the offsets and widths of its OUT_FIELDS, the layout's one definition.
#ifndef SHAPER_OUT_WIDTH
#error "build through shaper/sim/native.py: it defines the packed layout (OUT_FIELDS)"
#endif
namespace packed {
constexpr int ctrl = SHAPER_OUT_CTRL, relaunch = SHAPER_OUT_RELAUNCH, revive = SHAPER_OUT_REVIVE,
              polygon_qpos = SHAPER_OUT_POLYGON_QPOS, polygon_qvel = SHAPER_OUT_POLYGON_QVEL,
              cannon_quat = SHAPER_OUT_CANNON_QUAT, shape = SHAPER_OUT_SHAPE,
              kick = SHAPER_OUT_KICK, polygon_dqvel = SHAPER_OUT_POLYGON_DQVEL,
              width = SHAPER_OUT_WIDTH;
constexpr int ctrl_width = SHAPER_OUT_CTRL_WIDTH;   // checked against the model's nu
static_assert(SHAPER_OUT_RELAUNCH_WIDTH == 1 && SHAPER_OUT_REVIVE_WIDTH == 1 &&
                  SHAPER_OUT_SHAPE_WIDTH == 1 && SHAPER_OUT_KICK_WIDTH == 1,
              "relaunch, revive, shape and kick are one float each");
static_assert(SHAPER_OUT_POLYGON_QPOS_WIDTH == 3 && SHAPER_OUT_POLYGON_QVEL_WIDTH == 3 &&
                  SHAPER_OUT_POLYGON_DQVEL_WIDTH == 3,
              "the polygon has three planar joints");
static_assert(SHAPER_OUT_CANNON_QUAT_WIDTH == 4, "cannon_quat is a quaternion");
}  // namespace packed

// One simulation's state row: native.py compiles this file with its STATE_FIELDS, the row's one
// definition, as SHAPER_STATE_FIELDS(ARRAY, SCALAR): ARRAY(field, size) for mjData's array
// `field` of the model's `size` floats, SCALAR(field) for one.
#ifndef SHAPER_STATE_FIELDS
#error "build through shaper/sim/native.py: it defines the state row (STATE_FIELDS)"
#endif

int StateWidth(const mjModel* m) {
  int width = 0;
#define SHAPER_ARRAY_WIDTH(field, size) width += m->size;
#define SHAPER_SCALAR_WIDTH(field) width += 1;
  SHAPER_STATE_FIELDS(SHAPER_ARRAY_WIDTH, SHAPER_SCALAR_WIDTH)
#undef SHAPER_ARRAY_WIDTH
#undef SHAPER_SCALAR_WIDTH
  return width;
}

struct Context {
  std::vector<mjModel*> models;  // [0]: the scene as compiled; [1 + s]: shape s in play
  std::vector<mjData*> data;
  std::vector<int> model_of;     // per simulation, an index into models
  int substeps;
  int nthread;
  int polygon_qpos[3], polygon_dof[3], cannon_mocap;
  int state_width;               // StateWidth of the scene
  double physics_seconds = 0;
  ~Context() {
    for (mjData* d : data) mj_deleteData(d);
    for (mjModel* m : models) mj_deleteModel(m);
  }
};

// A call holds its context for as long as it runs: a context destroyed meanwhile (its
// Python owner collected while a program was still in flight) is freed after the call.
std::mutex registry_mu;
std::vector<std::shared_ptr<Context>> registry;

std::shared_ptr<Context> Find(int id) {
  std::lock_guard<std::mutex> lock(registry_mu);
  if (id < 0 || id >= static_cast<int>(registry.size())) return nullptr;
  return registry[id];
}

// The rules' output for one simulation into its mjData, in the Batch loop's order. Returns
// false for a shape the scene does not have (the rules pick none such).
bool WriteBack(Context& c, int sim, const float* row) {
  mjData* d = c.data[sim];
  const mjModel* m = c.models[c.model_of[sim]];
  for (int k = 0; k < m->nu; ++k) d->ctrl[k] = row[packed::ctrl + k];
  if (row[packed::revive] > 0) {  // a blown-up simulation starts over; its clock runs on
    double time = d->time;
    mj_resetData(m, d);
    d->time = time;
  }
  if (row[packed::relaunch] > 0) {
    for (int k = 0; k < 3; ++k) {
      d->qpos[c.polygon_qpos[k]] = row[packed::polygon_qpos + k];
      d->qvel[c.polygon_dof[k]] = row[packed::polygon_qvel + k];
    }
    for (int k = 0; k < 4; ++k) d->mocap_quat[4 * c.cannon_mocap + k] = row[packed::cannon_quat + k];
    const float shape = row[packed::shape];
    if (!(shape >= 0 && 1 + shape < static_cast<float>(c.models.size()))) return false;
    c.model_of[sim] = 1 + static_cast<int>(shape);
  }
  if (row[packed::kick] > 0) {  // the polygon's drag: a velocity change the rules computed
    for (int k = 0; k < 3; ++k) d->qvel[c.polygon_dof[k]] += row[packed::polygon_dqvel + k];
  }
  return true;
}

void ReadState(const Context& c, int sim, float* row) {
  const mjModel* m = c.models[0];
  const mjData* d = c.data[sim];
  int at = 0;
#define SHAPER_READ_ARRAY(field, size) \
  for (int k = 0; k < m->size; ++k) row[at++] = static_cast<float>(d->field[k]);
#define SHAPER_READ_SCALAR(field) row[at++] = static_cast<float>(d->field);
  SHAPER_STATE_FIELDS(SHAPER_READ_ARRAY, SHAPER_READ_SCALAR)
#undef SHAPER_READ_ARRAY
#undef SHAPER_READ_SCALAR
}

// One control step of every simulation, on XLA's own intra-op threads (the ones that run the
// rules, so no other thread competes with them for the cores): the calling thread and up to
// nthread - 1 helpers take simulations from a shared counter, and the call returns once every
// simulation is done (a helper that starts late finds none left).
struct Shared {
  std::atomic<int> next{0};
  std::atomic<int> done{0};
  std::atomic<int> failed{-1};   // a simulation whose step failed, if any
  std::mutex mu;
  std::string error;             // what failed first
};

ffi::Error Step(ffi::ThreadPool pool, ffi::Buffer<ffi::S32> context, ffi::Buffer<ffi::F32> out,
                ffi::ResultBuffer<ffi::F32> state) {
  const int id = context.typed_data()[0];
  std::shared_ptr<Context> held = Find(id);
  Context* c = held.get();
  if (c == nullptr) {
    return ffi::Error::InvalidArgument("shaper_step: no native context " + std::to_string(id));
  }
  const int nsim = static_cast<int>(c->data.size());
  const size_t want_out = static_cast<size_t>(nsim) * packed::width;
  const size_t want_state = static_cast<size_t>(nsim) * c->state_width;
  if (out.element_count() != want_out || state->element_count() != want_state) {
    return ffi::Error::InvalidArgument(
        "shaper_step: context " + std::to_string(id) + " has " + std::to_string(nsim) +
        " simulations: the output rows need " + std::to_string(want_out) + " floats, got " +
        std::to_string(out.element_count()) + "; the states " + std::to_string(want_state) +
        ", got " + std::to_string(state->element_count()));
  }
  const float* rows = out.typed_data();
  float* states = state->typed_data();
  auto t0 = std::chrono::steady_clock::now();
  auto shared = std::make_shared<Shared>();
  auto fail = [](Shared& sh, int sim, const std::string& what) {
    std::lock_guard<std::mutex> lock(sh.mu);
    if (sh.failed.load() < 0) {
      sh.failed.store(sim);
      sh.error = what;
    }
  };
  auto drain = [c, rows, states, nsim, fail](Shared& sh) {
    for (int sim = sh.next.fetch_add(1); sim < nsim; sim = sh.next.fetch_add(1)) {
      const float* row = rows + static_cast<size_t>(sim) * packed::width;
      try {
        if (WriteBack(*c, sim, row)) {
          const mjModel* m = c->models[c->model_of[sim]];
          for (int s = 0; s < c->substeps; ++s) mj_step(m, c->data[sim]);
        } else {
          fail(sh, sim, "shape " + std::to_string(row[packed::shape]) + " is not one of the " +
                            std::to_string(c->models.size() - 1) + " shapes");
        }
      } catch (const std::exception& e) {  // a MuJoCo error, where its handler throws
        fail(sh, sim, e.what());
      }
      ReadState(*c, sim, states + static_cast<size_t>(sim) * c->state_width);
      sh.done.fetch_add(1);
    }
  };
  const int helpers = std::min<int64_t>(c->nthread - 1, pool.num_threads());
  for (int k = 0; k < helpers; ++k) pool.Schedule([shared, drain] { drain(*shared); });
  drain(*shared);
  while (shared->done.load() < nsim) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
  }
  c->physics_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (shared->failed.load() >= 0) {
    return ffi::Error::Internal("shaper_step: simulation " + std::to_string(shared->failed.load()) +
                                ": " + shared->error);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ShaperStep, Step,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

extern "C" {

// A context of nsim simulations; models: the scene as compiled, then one per shape in play.
// ids: polygon qpos (3), polygon dofs (3), the cannon's mocap id. Returns the context's id, or
// -1 with a message in err.
int shaper_create(const mjModel** models, int nmodel, int nsim, int nthread, int substeps,
                  const int* ids, char* err, int nerr) {
  if (nmodel < 2 || nsim < 1 || nthread < 1 || substeps < 1) {
    std::snprintf(err, nerr, "nmodel=%d nsim=%d nthread=%d substeps=%d: need >= 2, >= 1, >= 1, >= 1",
                  nmodel, nsim, nthread, substeps);
    return -1;
  }
  const mjModel* m0 = models[0];
  for (int k = 1; k < nmodel; ++k) {
    const mjModel* m = models[k];
    if (m->nq != m0->nq || m->nv != m0->nv || m->nu != m0->nu || m->nmocap != m0->nmocap ||
        m->nsensordata != m0->nsensordata || m->ngeom != m0->ngeom) {
      std::snprintf(err, nerr, "model %d: its sizes differ from model 0's (one scene, each shape "
                    "in play, is needed)", k);
      return -1;
    }
  }
  if (packed::ctrl_width != m0->nu) {
    std::snprintf(err, nerr, "layout: ctrl is %d wide, the model has nu=%d actuators",
                  packed::ctrl_width, m0->nu);
    return -1;
  }
  for (int k = 0; k < 3; ++k) {
    if (ids[k] < 0 || ids[k] >= m0->nq || ids[3 + k] < 0 || ids[3 + k] >= m0->nv) {
      std::snprintf(err, nerr, "polygon qpos address %d / dof %d: need < nq=%d / nv=%d", ids[k],
                    ids[3 + k], m0->nq, m0->nv);
      return -1;
    }
  }
  if (ids[6] < 0 || ids[6] >= m0->nmocap) {
    std::snprintf(err, nerr, "cannon mocap id %d: need < nmocap=%d", ids[6], m0->nmocap);
    return -1;
  }
  auto c = std::make_shared<Context>();
  for (int k = 0; k < nmodel; ++k) {
    mjModel* m = mj_copyModel(nullptr, models[k]);
    if (m == nullptr) {
      std::snprintf(err, nerr, "mj_copyModel failed for model %d", k);
      return -1;
    }
    c->models.push_back(m);
  }
  const mjModel* m = c->models[0];
  for (int i = 0; i < nsim; ++i) {
    mjData* d = mj_makeData(m);
    if (d == nullptr) {
      std::snprintf(err, nerr, "mj_makeData failed for simulation %d", i);
      return -1;
    }
    c->data.push_back(d);
  }
  c->model_of.assign(nsim, 0);
  c->substeps = substeps;
  c->nthread = nthread;
  for (int k = 0; k < 3; ++k) {
    c->polygon_qpos[k] = ids[k];
    c->polygon_dof[k] = ids[3 + k];
  }
  c->cannon_mocap = ids[6];
  c->state_width = StateWidth(m);
  std::lock_guard<std::mutex> lock(registry_mu);
  registry.push_back(std::move(c));
  return static_cast<int>(registry.size()) - 1;
}

void shaper_destroy(int id) {
  std::lock_guard<std::mutex> lock(registry_mu);
  if (id >= 0 && id < static_cast<int>(registry.size())) registry[id].reset();
}

// Every simulation back to the model's defaults at time 0, the scene as compiled, and
// mocap bodies where the episode places them: mocap_pos (nsim, nmocap, 3), mocap_quat
// (nsim, nmocap, 4).
int shaper_start(int id, const double* mocap_pos, const double* mocap_quat) {
  std::shared_ptr<Context> c = Find(id);
  if (c == nullptr) return -1;
  const mjModel* m = c->models[0];
  for (size_t i = 0; i < c->data.size(); ++i) {
    mjData* d = c->data[i];
    mj_resetData(m, d);
    d->time = 0;
    c->model_of[i] = 0;
    std::memcpy(d->mocap_pos, mocap_pos + 3 * m->nmocap * i, sizeof(double) * 3 * m->nmocap);
    std::memcpy(d->mocap_quat, mocap_quat + 4 * m->nmocap * i, sizeof(double) * 4 * m->nmocap);
  }
  c->physics_seconds = 0;
  return 0;
}

// Seconds spent in shaper_step since the last shaper_start: what the backend reports as physics.
double shaper_physics_seconds(int id) {
  std::shared_ptr<Context> c = Find(id);
  return c == nullptr ? -1.0 : c->physics_seconds;
}

// Floats of one state row of the context: native.py checks them against its STATE_FIELDS.
int shaper_state_width(int id) {
  std::shared_ptr<Context> c = Find(id);
  return c == nullptr ? -1 : c->state_width;
}

}  // extern "C"
