// STUB: being implemented.
#include "surfgrind/sim/contact/contact_solver.h"

#include <limits>

namespace surfgrind::sim {
double WheelGap(const WheelSpec&, double, double) { return std::numeric_limits<double>::infinity(); }
struct ContactSolver::Impl {
  WheelSpec wheel;
  ContactGrid grid;
};
ContactSolver::ContactSolver(const WheelSpec& wheel, const ContactGrid& grid, const ContactSolverOptions&)
    : impl_(std::make_unique<Impl>(Impl{wheel, grid})) {}
ContactSolver::~ContactSolver() = default;
const ContactGrid& ContactSolver::grid() const { return impl_->grid; }
const WheelSpec& ContactSolver::wheel() const { return impl_->wheel; }
ContactResult ContactSolver::SolvePosition(std::span<const float>, std::span<const uint8_t>, double, std::span<float>) { return {}; }
ContactResult ContactSolver::SolveForce(std::span<const float>, std::span<const uint8_t>, double, std::span<float>) { return {}; }
void ContactSolver::set_warm_start(bool) {}
}  // namespace surfgrind::sim
