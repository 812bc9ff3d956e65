"""Bring your own network: a plain PyTorch MLP of Benchmark 1's step, trained on the plant's simulator,
exported to ONNX and read by surrogate_nmpc. Walk-through: docs/bring-your-own-network.md.

    python examples/bring_your_own_network.py [OUT.onnx]      # default examples/user-b1.onnx
    surrogate-nmpc bench examples/user-b1.onnx --plant b1     # then every embedding on that file
"""

import sys
import time
import warnings

import numpy as np
import torch

from surrogate_nmpc.plants.pfr import IsothermalPFRPlant
from surrogate_nmpc.surrogates import from_torch

out = sys.argv[1] if len(sys.argv) > 1 else "examples/user-b1.onnx"
torch.manual_seed(0)
torch.set_num_threads(1)  # a small network: one thread is fastest
plant = IsothermalPFRPlant()  # Benchmark 1 ("b1"): C at 10 nodes; inputs C_in, F; dt = 0.1
n_x, n_u = int(np.prod(plant.state_shape)), plant.n_inputs  # 1 field x 10 nodes, 2 inputs

# 1. Data: states and inputs uniform in the plant's box, the next state from its simulator (RK45 over dt).
rng = np.random.default_rng(0)
x_lo, x_hi = plant.state_bounds()
u_lo, u_hi = plant.input_bounds()
n = 5000
x = rng.uniform(x_lo, x_hi, (n, *plant.state_shape))  # (n, fields, nodes)
u = rng.uniform(u_lo, u_hi, (n, n_u))
t0 = time.perf_counter()
x_next = np.stack([plant.simulate(xi, ui) for xi, ui in zip(x, u)])
print(f"simulated {n} steps in {time.perf_counter() - t0:.1f} s")
# the flat layout: [state flattened fields x nodes, inputs] in, next state flattened the same way out
v = torch.tensor(np.concatenate([x.reshape(n, n_x), u], axis=1), dtype=torch.float32)
y = torch.tensor(x_next.reshape(n, n_x), dtype=torch.float32)
v_train, y_train, v_test, y_test = v[:4500], y[:4500], v[4500:], y[4500:]


# 2. The network: z-score normalization of inputs and outputs inside it, widths 24 and 16, tanh.
class UserMLP(torch.nn.Module):
    def __init__(self, v, y):
        super().__init__()
        self.register_buffer("v_mean", v.mean(0))
        self.register_buffer("v_std", v.std(0))
        self.register_buffer("y_mean", y.mean(0))
        self.register_buffer("y_std", y.std(0))
        self.body = torch.nn.Sequential(
            torch.nn.Linear(v.shape[1], 24),
            torch.nn.Tanh(),
            torch.nn.Linear(24, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, y.shape[1]),
        )

    def forward(self, v):
        return self.y_mean + self.y_std * self.body((v - self.v_mean) / self.v_std)


model = UserMLP(v_train, y_train)

# 3. Training: Adam on the mean squared error, minibatches of 250, the learning rate from 1e-2 to 1e-4.
epochs = 4000
optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, epochs, eta_min=1e-4)
t0 = time.perf_counter()
for epoch in range(1, epochs + 1):
    for batch in torch.randperm(len(v_train)).split(250):
        optimizer.zero_grad()
        loss = ((model(v_train[batch]) - y_train[batch]) ** 2).mean()
        loss.backward()
        optimizer.step()
    schedule.step()
    if epoch % 500 == 0:
        with torch.no_grad():
            rmse = [
                ((model(a) - b) ** 2).mean().sqrt().item() for a, b in ((v_train, y_train), (v_test, y_test))
            ]
        print(
            f"epoch {epoch:4d}  RMSE train {rmse[0]:.2e}  test {rmse[1]:.2e} mol/L  {time.perf_counter() - t0:.0f} s"
        )
model.eval().requires_grad_(False)

# 4. Export: the TorchScript exporter (dynamo=False needs only the onnx package), any batch size.
warnings.filterwarnings("ignore", "You are using the legacy TorchScript", DeprecationWarning)
torch.onnx.export(
    model,
    (v[:1],),
    out,
    dynamo=False,
    input_names=["v"],
    output_names=["x_next"],
    dynamic_axes={"v": {0: "batch"}, "x_next": {0: "batch"}},
)
print(f"wrote {out}")

# 5. What surrogate_nmpc reads: the same network, in float64 (from_torch reads the module through the
# same export; the file itself goes in as surrogate "onnx" with option model = OUT.onnx).
surrogate = from_torch(model, plant)
ours = surrogate.predict(x[4500:], u[4500:])  # (500, fields, nodes), float64
v_check = torch.tensor(np.concatenate([x[4500:].reshape(-1, n_x), u[4500:]], axis=1))
with torch.no_grad():
    theirs = model(v_check.float()).numpy().reshape(ours.shape)  # what the module computes (float32)
    exact = model.double()(v_check).numpy().reshape(ours.shape)  # the same weights in float64
print("from_torch(model, plant).predict against the module on the 500 test points, largest difference:")
print(f"  {np.abs(ours - theirs).max():.1e} mol/L against the module in float32 (float32 rounding)")
print(f"  {np.abs(ours - exact).max():.1e} mol/L against its weights in float64 (the reading is exact)")
print(f"  {np.abs(ours - x_next[4500:]).max():.1e} mol/L against the simulator (the network's own error)")
