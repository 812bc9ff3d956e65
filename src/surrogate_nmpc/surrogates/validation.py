"""How closely a surrogate follows the mechanistic discrete model (backward Euler on the same grid).

Two checks, every error divided by its field's range (from `plant.state_bounds()`):
- one step, on fresh uniform samples of the state and input boxes (the training distribution):
  the normalized residual of `physics_loss` and the error against the solved backward-Euler step;
- open-loop rollouts of `horizon` steps, the surrogate fed its own predictions, against the
  mechanistic model under the same inputs. Uniform random states are not profiles a reactor can
  have (neighbouring nodes are independent), so rollouts start from reachable states: the plant's
  initial state advanced `warmup` steps under random piecewise-constant inputs (uniform over the
  input box, each held `hold` steps). Trajectories whose mechanistic states leave the state bounds
  anywhere in warm-up or window are rejected, since the NMPC keeps its predictions inside them.
"""

from __future__ import annotations

from pydantic import ConfigDict, Field

from ..errors import PlantSimulationError
from .physics_loss import SamplingRanges


class ValidationConfig(SamplingRanges):
    """`state_ranges` / `input_ranges` change where the one-step samples are drawn (not the rollouts)."""

    model_config = ConfigDict(extra="forbid")

    samples: int = Field(10_000, ge=1, description="fresh uniform samples for the one-step check")
    rollouts: int = Field(100, ge=1)
    horizon: int = Field(40, ge=1, description="steps of each open-loop rollout (the NMPC horizon P)")
    warmup: int = Field(40, ge=0, description="steps from the initial state before a rollout starts")
    hold: int = Field(10, ge=1, description="steps each random input is held")
    seed: int = 12345


#: entries of the batched Newton Jacobians held at once (2^25 doubles = 256 MB): larger batches go in chunks
JACOBIAN_ENTRIES = 2**25


def mechanistic_step(plant, x, u, tol: float = 1e-11, max_iter: int = 30):
    """x_{k+1} of the backward-Euler model for a batch (one call; a loop over steps keeps one `BackwardEulerNewton`)."""
    return BackwardEulerNewton(plant, tol, max_iter)(x, u)


class BackwardEulerNewton:
    """x_{k+1} of the backward-Euler model for batches, by Newton's method with batched Jacobians (torch),
    in chunks small enough that the Jacobians fit in memory (Benchmark 3: 250 x 250 per sample).

    The residual scaling and the Jacobian's colouring depend on the plant only, so they are made at
    the first call and kept for every later step."""

    def __init__(self, plant, tol: float = 1e-11, max_iter: int = 30):
        self.plant, self.tol, self.max_iter = plant, tol, max_iter
        self.chunk = max(1, JACOBIAN_ENTRIES // plant.n_states**2)
        self.normalized = self.jacobian = None

    def __call__(self, x, u):
        import torch

        from .physics_loss import PhysicsLoss

        if self.jacobian is None:
            n = self.plant.n_states
            self.normalized = normalized = PhysicsLoss(self.plant, x.dtype, x.device).normalized_residual
            self.jacobian = ColouredJacobian(lambda xn, xk, uk: normalized(xn, xk, uk).reshape(n), x[0], u[0])
        return torch.cat(
            [self._solve(x[i : i + self.chunk], u[i : i + self.chunk]) for i in range(0, len(x), self.chunk)]
        )

    def _solve(self, x, u):
        import torch

        n = self.plant.n_states
        x_next = x.clone()
        for _ in range(self.max_iter):
            residual = self.normalized(x_next, x, u).reshape(-1, n)
            if residual.abs().max() < self.tol:
                return x_next
            step = torch.linalg.solve(self.jacobian(x_next, x, u), residual)
            x_next = x_next - step.reshape(x.shape)
        raise PlantSimulationError(
            f"plant {self.plant.NAME}: batched backward-Euler Newton did not converge in {self.max_iter} iterations"
        )


class ColouredJacobian:
    """Batched Jacobians of r(x_next, x, u) in x_next from one forward tangent per column colour.

    A discretized PDE couples each node to a few neighbours only, so columns that share no row can
    be seeded together (Benchmark 3: 10 tangents instead of 250). The sparsity comes from one dense
    Jacobian at a perturbed sample point. A pattern that missed an entry would corrupt the entries
    sharing its colour, but the Newton loop checks its residual, so that could only end in a
    convergence error, never in a wrong step."""

    def __init__(self, residual, x, u):
        import torch

        from ..numerics.sparsity import greedy_colouring, shared_rows

        self.residual = residual
        noise = torch.rand((2, *x.shape), generator=torch.Generator().manual_seed(0), dtype=x.dtype).to(
            x.device
        )
        # x_next near x, nudged up so that no node sits at an exact zero where a derivative could vanish
        probe = x * (1 + 0.1 * noise[0]) + 1e-3 * x.abs().max() * noise[1]
        self.pattern = torch.func.jacrev(residual)(probe, x, u).reshape(x.numel(), x.numel()) != 0
        self.colours = torch.as_tensor(
            greedy_colouring(shared_rows(self.pattern.cpu().numpy())), device=x.device
        )
        n_colours = int(self.colours.max()) + 1
        self.seed = torch.zeros((len(self.colours), n_colours), dtype=x.dtype, device=x.device)
        self.seed[torch.arange(len(self.colours)), self.colours] = 1.0

    def __call__(self, x_next, x, u):
        import torch

        shape = x_next.shape[1:]

        def compressed(xn, xk, uk):  # (n, n_colours): column c sums the columns of colour c
            tangents = self.seed.T.reshape(-1, *shape)
            return torch.func.vmap(
                lambda t: torch.func.jvp(lambda y: self.residual(y, xk, uk), (xn,), (t,))[1]
            )(tangents).T

        packed = torch.func.vmap(compressed)(x_next, x, u)
        return torch.where(self.pattern, packed[:, :, self.colours], 0.0)


def _per_field(plant, values) -> dict[str, float]:
    return {name: float(v) for name, v in zip(plant.FIELDS, values)}


def _piecewise_constant_inputs(plant, n: int, steps: int, hold: int, generator, dtype):
    import torch

    lo, hi = (torch.as_tensor(b, dtype=dtype) for b in plant.input_bounds())
    segments = -(-steps // hold)
    values = lo + (hi - lo) * torch.rand((n, segments, plant.n_inputs), generator=generator, dtype=dtype)
    return values.repeat_interleave(hold, dim=1)[:, :steps]


def mechanistic_trajectories(plant, x0, u, progress: bool = False):
    """States (n, steps + 1, fields, nodes) of the backward-Euler model from x0 (n, ...) under inputs u (n, steps, n_inputs)."""
    import torch

    from ..progress import progress_bar

    step, states = BackwardEulerNewton(plant), [x0]
    for k in progress_bar(
        range(u.shape[1]), desc=f"simulate {plant.NAME}", unit="step", disable=not progress, leave=False
    ):
        states.append(step(states[-1], u[:, k]))
    return torch.stack(states, dim=1)


def _within_bounds(x, lo, hi):
    """Per leading index: every state in it within the state bounds (1e-9 of slack for Newton's last digits)."""
    return ((x >= lo - 1e-9) & (x <= hi + 1e-9)).flatten(1).all(dim=1)


#: trajectories drawn at least per round of `reachable_states`, so that a last round is not one unlucky draw
MIN_TRAJECTORIES = 16


def reachable_states(plant, n: int, generator, steps: int = 80, hold: int = 10, progress: bool = False):
    """n states (float64) the mechanistic model reaches from the initial state under random piecewise-constant
    inputs (as in the rollouts' warm-up), taken from ceil(n / steps) trajectories of `steps` steps (at
    least MIN_TRAJECTORIES); states outside the state bounds are dropped and made up by further rounds."""
    import torch

    dtype = torch.float64  # the Newton tolerance needs it
    lo, hi = (torch.as_tensor(b, dtype=dtype) for b in plant.state_bounds())
    x0 = torch.as_tensor(plant.initial_state(), dtype=dtype)
    kept, count = [], 0
    while count < n:
        batch = max(-(-(n - count) // steps), MIN_TRAJECTORIES)
        u = _piecewise_constant_inputs(plant, batch, steps, hold, generator, dtype)
        x = mechanistic_trajectories(plant, x0.expand(batch, *plant.state_shape), u, progress)[:, 1:].flatten(
            0, 1
        )
        inside = x[_within_bounds(x, lo, hi)]
        if len(inside) == 0:
            raise PlantSimulationError(
                f"plant {plant.NAME}: {batch} random input sequences left the state bounds at every step"
            )
        kept.append(inside)
        count += len(inside)
    return torch.cat(kept)[:n]


def feasible_rollouts(
    plant, config: ValidationConfig, generator, max_tries: int = 100, moves: int | None = None
):
    """Start states (n, fields, nodes), inputs (n, horizon, n_inputs), mechanistic states (n, horizon + 1, ...),
    and how many sequences were drawn and how many of them stayed inside the state bounds. With
    `moves`, each window's inputs are held after its first `moves` steps (as an NMPC's control horizon)."""
    import torch

    dtype = torch.float64
    lo, hi = (torch.as_tensor(b, dtype=dtype) for b in plant.state_bounds())
    x0 = torch.as_tensor(plant.initial_state(), dtype=dtype)
    steps = config.warmup + config.horizon
    kept_u, kept_x, tried, accepted = [], [], 0, 0
    while accepted < config.rollouts:
        if tried >= max_tries * config.rollouts:
            raise PlantSimulationError(
                f"plant {plant.NAME}: only {accepted} of {tried} random input sequences kept "
                f"the mechanistic model inside the state bounds for {steps} steps"
            )
        batch = 2 * config.rollouts
        u = _piecewise_constant_inputs(plant, batch, steps, config.hold, generator, dtype)
        if moves is not None:
            last = config.warmup + moves - 1
            u[:, last + 1 :] = u[:, last : last + 1]
        x = mechanistic_trajectories(plant, x0.expand(batch, *plant.state_shape), u)
        inside = _within_bounds(x, lo, hi)
        kept_u.append(u[inside])
        kept_x.append(x[inside])
        tried, accepted = tried + batch, accepted + int(inside.sum())
    u, x = torch.cat(kept_u)[: config.rollouts], torch.cat(kept_x)[: config.rollouts]
    return x[:, config.warmup], u[:, config.warmup :], x[:, config.warmup :], tried, accepted


def validate(plant, network, config: ValidationConfig | None = None, horizon_model=None) -> dict:
    """Normalized errors of `network` (a float64 torch module x, u -> x_next) per state field, and of
    its rollouts per step. `horizon_model`, (predict, M) of a horizon surrogate (predict: x_0 (n, ...)
    and moves (n, M, n_inputs) -> x_1 .. x_P): its rollouts are one call each, over its own P steps,
    under M moves held after the last."""
    import torch

    from .physics_loss import PhysicsLoss, uniform_samples

    config = config or ValidationConfig()
    config.box(plant)  # a range naming no field or input is refused before any work
    moves = None
    if horizon_model is not None:
        moves = horizon_model[1]
        config = config.model_copy(update={"horizon": plant.config.prediction_horizon})
    generator = torch.Generator().manual_seed(config.seed)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in plant.state_bounds())
    span = hi - lo

    def rms(e, dims):
        return e.square().mean(dim=dims).sqrt()

    with torch.no_grad():
        x, u = uniform_samples(plant, config.samples, generator, box=config.box(plant))
        predicted = network(x, u)
        residual = PhysicsLoss(plant).normalized_residual(predicted, x, u)
        error = (predicted - mechanistic_step(plant, x, u)) / span
        start, inputs, reference, tried, accepted = feasible_rollouts(plant, config, generator, moves=moves)
        if horizon_model is not None:
            predicted_states = horizon_model[0](start, inputs[:, :moves])
        else:
            states = [start]
            for k in range(config.horizon):
                states.append(network(states[-1], inputs[:, k]))
            predicted_states = torch.stack(states[1:], dim=1)
        rollout_error = (predicted_states - reference[:, 1:]) / span
    fields = (0, 1, 3)  # all but the field axis of (rollout, step, field, node)
    return {
        "plant": plant.NAME,
        "one_step_rms": _per_field(plant, rms(error, (0, 2))),
        "one_step_max": _per_field(plant, error.abs().amax(dim=(0, 2))),
        "one_step_residual_rms": _per_field(plant, rms(residual, (0, 2))),
        "rollout_rms": _per_field(plant, rms(rollout_error, fields)),
        "rollout_max": _per_field(plant, rollout_error.abs().amax(dim=fields)),
        "rollout_rms_per_step": {
            name: [float(v) for v in values]
            for name, values in zip(plant.FIELDS, rms(rollout_error, (0, 3)).T)
        },
        "rollouts_drawn": tried,
        "rollouts_inside_bounds": accepted,
        "settings": config.model_dump(),
    }
