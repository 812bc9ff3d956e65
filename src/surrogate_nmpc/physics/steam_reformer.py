"""Benchmark 3: methane steam reforming in an isothermal packed-bed PFR, Xu–Froment (1989) kinetics.

Species s = (CH4, H2O, H2, CO, CO2); reactions (1) CH4 + H2O ⇌ CO + 3 H2, (2) CO + H2O ⇌ CO2 + H2,
(3) CH4 + 2 H2O ⇌ CO2 + 4 H2. States are the molar flows F_s on the nodes; the balance acts on the
concentrations C_s = y_s P/(R T):  dC_s/dt = -(1/A) dF_s/dz + rho_c sum_j nu_js r_j.
Units (the reference study's): F mmol/s, z cm, A cm², C mmol/cm³, p bar, T K, rho_c g/cm³; the rate
formulas give kmol/(kg h), divided by 3.6 to mmol/(g s). T is an input, so everything that
depends on it (rate and equilibrium constants) is array code too.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

from .ops import ArrayOps
from .transport import upwind_difference

SPECIES = ("CH4", "H2O", "H2", "CO", "CO2")
CH4, H2O, H2, CO, CO2 = range(5)
#: nu_js, one row per reaction, species in `SPECIES` order
STOICHIOMETRY = ((-1, -1, 3, 1, 0), (0, -1, 1, -1, 1), (-1, -2, 4, 0, 1))

GAS_CONSTANT = 8.314  # J/(mol K)
#: R in bar cm³/(mmol K): 1 J = 10 bar cm³
GAS_CONSTANT_BAR_CM3_MMOL = GAS_CONSTANT * 1e-2
#: kmol/(kg h) -> mmol/(g s)
RATE_UNIT_FACTOR = 1 / 3.6
REFERENCE_TEMPERATURE = 298.15  # K

#: Xu & Froment (1989): (pre-exponential factor, activation energy or adsorption enthalpy in kJ/mol),
#: k = A exp(-E/(R T)) and K_a = B exp(-dH_a/(R T)), bar basis
XU_FROMENT_KINETICS = {
    "k1": (4.225e15, 240.1),
    "k2": (1.955e6, 67.13),
    "k3": (1.020e15, 243.9),
    "K_CO": (8.23e-5, -70.65),
    "K_H2": (6.12e-9, -82.90),
    "K_CH4": (6.65e-4, -38.28),
    "K_H2O": (1.77e5, 88.68),
}
#: Xu–Froment's fits ln K = a + b/T for reactions 1 and 2 (K1 in bar², K2 dimensionless); K3 = K1 K2
XU_FROMENT_EQUILIBRIUM_FITS = ((30.114, -26830.0), (-4.036, 4400.0))

#: standard enthalpy and Gibbs energy of formation at 298.15 K, kJ/mol, in `SPECIES` order (H2O gas)
FORMATION_ENTHALPY = (-74.85, -241.80, 0.0, -110.54, -393.51)
FORMATION_GIBBS = (-50.84, -228.60, 0.0, -137.28, -394.38)
#: Cp = a + b T + c T² + d T³ + e T⁴ in J/(mol K), one row per species
HEAT_CAPACITY = (
    (34.942, -3.9957e-2, 1.9184e-4, -1.5303e-7, 3.9321e-11),
    (33.933, -8.4186e-3, 2.9906e-5, -1.7825e-8, 3.6934e-12),
    (25.399, 2.0178e-2, -3.8549e-5, 3.1880e-8, -8.7585e-12),
    (29.556, -6.5807e-3, 2.0130e-5, -1.2227e-8, 2.2617e-12),
    (27.437, 4.2315e-2, -1.9555e-5, 3.9968e-9, -2.9872e-13),
)

EquilibriumRoute = Literal["van-t-hoff", "xu-froment-fit"]


@functools.cache
def vant_hoff_coefficients(reaction: tuple[int, ...]) -> tuple[float, float, float, tuple[float, ...]]:
    """(c, a, b, (d_1..d_4)) with ln K(T) = c + a/T + b ln T + sum_n d_n T^n, paper eqs A.7–A.12 integrated.

    With dCp = sum_n g_n T^n: dH(T) = J + sum_n g_n T^(n+1)/(n+1), J = dH° - sum_n g_n T0^(n+1)/(n+1),
    and ln K(T) = -dG°/(R T0) + (1/R) [J (1/T0 - 1/T) + g_0 ln(T/T0) + sum_{n>=1} g_n (T^n - T0^n)/(n(n+1))].
    """
    r, t0 = GAS_CONSTANT, REFERENCE_TEMPERATURE
    dh = 1e3 * sum(nu * h for nu, h in zip(reaction, FORMATION_ENTHALPY))
    dg = 1e3 * sum(nu * g for nu, g in zip(reaction, FORMATION_GIBBS))
    g = [sum(nu * cp[n] for nu, cp in zip(reaction, HEAT_CAPACITY)) for n in range(5)]
    j = dh - sum(g[n] * t0 ** (n + 1) / (n + 1) for n in range(5))
    d = tuple(g[n] / (n * (n + 1) * r) for n in range(1, 5))
    c = -dg / (r * t0) + j / (r * t0) - g[0] * math.log(t0) / r - sum(d[n - 1] * t0**n for n in range(1, 5))
    return c, -j / r, g[0] / r, d


@dataclass(frozen=True)
class SteamReformerPFR:
    """The balance of Benchmark 3 on upwind nodes. States (F_CH4, F_H2O, F_H2, F_CO, F_CO2); inputs
    (F_CH4,in, F_H2O,in, T). The feed also carries H2 = h2_cofeed F_CH4,in (without it p_H2 = 0 at the
    inlet makes r1 and r3 singular) and no CO or CO2."""

    dz: float  # cm
    area: float  # cm²
    catalyst_density: float  # g/cm³
    pressure: float  # bar
    h2_cofeed: float
    #: (pre-exponential, kJ/mol) for k1, k2, k3, K_CO, K_H2, K_CH4, K_H2O
    kinetics: tuple[tuple[float, float], ...]
    equilibrium: EquilibriumRoute = "van-t-hoff"

    def arrhenius(self, temp, ops: ArrayOps):
        """k1, k2, k3, K_CO, K_H2, K_CH4, K_H2O at temperature `temp`."""
        return [a * ops.exp(-1e3 * e / (GAS_CONSTANT * temp)) for a, e in self.kinetics]

    def equilibrium_constants(self, temp, ops: ArrayOps):
        """K1 (bar²), K2, K3 (bar²) at temperature `temp`, by the configured route."""
        if self.equilibrium == "xu-froment-fit":
            k1, k2 = (ops.exp(a + b / temp) for a, b in XU_FROMENT_EQUILIBRIUM_FITS)
        else:
            k1, k2 = (self._vant_hoff(STOICHIOMETRY[j], temp, ops) for j in (0, 1))
        return k1, k2, k1 * k2

    @staticmethod
    def _vant_hoff(reaction, temp, ops: ArrayOps):
        c, a, b, d = vant_hoff_coefficients(reaction)
        polynomial = temp * (d[0] + temp * (d[1] + temp * (d[2] + temp * d[3])))
        return ops.exp(c + a / temp + b * ops.log(temp) + polynomial)

    def rates(self, partial_pressures, temp, ops: ArrayOps):
        """r1, r2, r3 in kmol/(kg h) (paper eqs A.1–A.4) from p_s (bar), one array per species."""
        p_ch4, p_h2o, p_h2, p_co, p_co2 = partial_pressures
        k1, k2, k3, k_co, k_h2, k_ch4, k_h2o = self.arrhenius(temp, ops)
        eq1, eq2, eq3 = self.equilibrium_constants(temp, ops)
        den = 1 + k_co * p_co + k_h2 * p_h2 + k_ch4 * p_ch4 + k_h2o * p_h2o / p_h2
        den2 = den * den
        r1 = k1 / p_h2**2.5 * (p_ch4 * p_h2o - p_h2**3 * p_co / eq1) / den2
        r2 = k2 / p_h2 * (p_co * p_h2o - p_h2 * p_co2 / eq2) / den2
        r3 = k3 / p_h2**3.5 * (p_ch4 * p_h2o**2 - p_h2**4 * p_co2 / eq3) / den2
        return r1, r2, r3

    def inlet_flows(self, u, ops: ArrayOps):
        """The feed flows, shaped (..., 5, 1)."""
        f_ch4 = u[..., 0:1]
        zero = 0 * f_ch4
        return ops.stack([f_ch4, u[..., 1:2], self.h2_cofeed * f_ch4, zero, zero])

    def partial_pressures(self, x):
        total = sum(x[..., s, :] for s in range(len(SPECIES)))
        return [x[..., s, :] * (self.pressure / total) for s in range(len(SPECIES))]

    def rhs(self, x, u, ops: ArrayOps):
        return self.balance(x, self.inlet_flows(u, ops), u[..., 2:3], ops)

    def balance(self, x, inlet, temp, ops: ArrayOps):
        """dC/dt at the nodes of `x` with the flows `inlet` (..., 5, 1) entering the first one."""
        rates = self.rates(self.partial_pressures(x), temp, ops)
        source = self.catalyst_density * RATE_UNIT_FACTOR
        out = []
        for s in range(len(SPECIES)):
            production = sum(nu[s] * r for nu, r in zip(STOICHIOMETRY, rates) if nu[s])
            dfdz = upwind_difference(x[..., s, :], inlet[..., s, :], self.dz, ops)
            out.append(-dfdz / self.area + source * production)
        return ops.stack(out)

    def accumulation(self, x, u, ops: ArrayOps):
        """C_s = p_s / (R T) in mmol/cm³."""
        molar_density = 1 / (GAS_CONSTANT_BAR_CM3_MMOL * u[..., 2:3])
        return ops.stack([p * molar_density for p in self.partial_pressures(x)])
