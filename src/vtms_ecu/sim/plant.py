"""The plant: the cells of :mod:`.layout` integrated by the linearly implicit Euler rule.

Per step the flows, film coefficients (temperature-dependent: viscosity, boiling), thermostat
lift and gas-side coefficients are evaluated at the step's start; the network is then linear,

    C (T1 - T0) / dt = -L T1 + b,

with L holding conduction, films, advection (upwind, mass-conserving) and the conductances to
the boundaries (cylinder gas, exhaust port gas, radiator air, under-hood air), and b their
boundary temperatures plus friction heat. The matrix (C/dt + L) is an M-matrix, so the step is
stable and free of overshoot at any dt, and because every internal term has zero column sum
the heat booked at the boundaries (evaluated at T1) equals the stored energy to round-off.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg.lapack import dgesv

from vtms_ecu.vehicle import Vehicle

from . import components as comp
from .effects import PlantEffect, StepContext, Term
from .engine import EngineGeometry, operating_points
from .layout import IDX, PATHS, RADIATOR_SEGMENTS, N, build_layout
from .properties import (
    AIR_CP_J_PER_KGK,
    AIR_R_J_PER_KGK,
    COOLANT_CP_J_PER_KGK,
    COOLANT_DENSITY_KG_M3,
    OIL_CP_J_PER_KGK,
    OIL_DENSITY_KG_M3,
    OIL_K_W_PER_MK,
    ZERO_DEGC_K,
    FloatArray,
    film_htc_W_per_m2K,
    oil_kinematic_viscosity_m2_s,
    oil_nu_scalar_m2_s,
    saturation_temperature_K,
)
from .records import PlantInputs, PlantState, PlantTrace

AMBIENT_PRESSURE_PA = 101325.0
_NU_OIL_REF = float(oil_kinematic_viscosity_m2_s(ZERO_DEGC_K + 90.0))
_OIL_REF_KG_S = 0.4
# Oil on the sump pan: laminar plate, h = 0.664 Re^0.5 Pr^(1/3) k / L; with Re = u L / nu and
# Pr = nu rho cp / k the viscosity enters as nu^(-1/6), the rest is this constant.
_OIL_PR_FACTOR = (OIL_DENSITY_KG_M3 * OIL_CP_J_PER_KGK / OIL_K_W_PER_MK) ** (1 / 3) * OIL_K_W_PER_MK
_N_REF = 3000 * math.pi / 30
#: Friction heat by where it is released (sums to 1): bearings to the gallery oil and the
#: crank train, rings and skirts to the liner and pistons, valve train to the head's oil, the
#: oil pump's work to the gallery oil.
FRICTION_SHARES = {
    "gallery_oil": 0.35 * 0.6 + 0.08,
    "crank_train": 0.35 * 0.4,
    "liner_top": 0.45 * 0.35,
    "liner_low": 0.45 * 0.35,
    "piston": 0.45 * 0.30,
    "head_oil": 0.12,
}
#: Share of the friction that is hydrodynamic (scales with oil viscosity), and its law.
HYDRODYNAMIC, COLD_EXPONENT, COLD_CAP = 0.6, 0.35, 3.0
#: Film coefficients, oil links and the saturation temperature change with the temperatures,
#: slowly against the fastest cell (~0.2 s): they are refreshed every REFRESH_S, the flows,
#: gas side, thermostat and fan every step. The step stays implicit and its energy exact.
REFRESH_S = 0.5
ENGINE_COOLANT = ("block_jacket_1", "block_jacket_2", "head_main_1", "head_main_2", "outlet")


LEDGER = ("gas", "port", "friction", "radiator", "underhood")


class Plant:
    """The engine and its circuits for one vehicle's engine data, with optional effects."""

    def __init__(
        self,
        vehicle: Vehicle,
        effects: Sequence[PlantEffect] = (),
        params: comp.PlantParams | None = None,
    ) -> None:
        self.geometry = EngineGeometry.from_engine(vehicle.engine)
        self.layout = lay = build_layout(self.geometry)
        p = params or comp.PlantParams()
        for e in effects:
            p = e.modify(p)
        self.params = p
        self.effects = tuple(effects)
        self.capacity = lay.capacity_J_per_K
        l_static = np.zeros((N, N))
        for a, b, g in lay.conduction:
            l_static[a, a] += g
            l_static[b, b] += g
            l_static[a, b] -= g
            l_static[b, a] -= g
        self._l_static = l_static
        i = IDX
        f = lay.films
        self._film = tuple(
            np.array([getattr(x, k) for x in f], dtype=np.float64)
            for k in ("area_m2", "flow_share", "flow_area_m2", "hydraulic_d_m", "length_m")
        )
        self._film_metal = np.array([x.metal for x in f])
        self._film_fluid = np.array([x.fluid for x in f])
        oil_pairs = [
            ("crank_train", "gallery_oil"),
            ("head_upper", "head_oil"),
            ("crankcase", "sump_oil"),
            ("sump_pan", "sump_oil"),
            ("liner_low", "sump_oil"),
            ("oil_cooler_oil", "oil_cooler_water"),
            ("head_main_2", "head_dead"),  # the dead zone's exchange with the main flow
        ]
        sa = np.concatenate([self._film_metal, [i[a] for a, _ in oil_pairs]]).astype(int)
        sb = np.concatenate([self._film_fluid, [i[b] for _, b in oil_pairs]]).astype(int)
        edges = [(i[u], i[d], k) for k, chain in enumerate(PATHS.values()) for u, d in
                 itertools.pairwise(chain)]  # fmt: skip
        self._path_names = tuple(PATHS)
        eu = np.array([e[0] for e in edges])
        ed = np.array([e[1] for e in edges])
        self._edge_path = np.array([e[2] for e in edges])
        # Boundaries that change every step: gas zones, port (walls and valves), outer surfaces.
        rads = [i[f"radiator_{k}"] for k in range(RADIATOR_SEGMENTS)]
        bnodes = [z[0] for z in lay.gas_zones] + [i["port_wall"], i["exhaust_valves"]]
        bnodes += [o[0] for o in lay.outer]
        self._n_gas = len(lay.gas_zones)
        self._outer_area = np.array([o[1] for o in lay.outer])
        self._gas_area = np.array([z[1] * z[2] for z in lay.gas_zones])
        self._gas_dt = np.array([z[3] for z in lay.gas_zones])
        bn = np.array(bnodes)
        # Constant boundaries: hoses to the under-hood air, radiator natural draught (1.5 W/K
        # per segment with no coolant flow), folded into the static matrix.
        self._hose_g = np.zeros(N)
        for node, g in lay.hose_loss_W_per_K:
            self._hose_g[node] += g
        self._radnat_g = np.zeros(N)
        self._radnat_g[rads] = 1.5
        l_static[np.diag_indices(N)] += self._hose_g + self._radnat_g
        # Inlet-referenced exchangers: the radiator segments on their inlet temperature.
        inl_node = np.array(rads)
        inl_ref = np.array([i["hose_in_3"], *rads[:-1]])
        # Piston cooling jets: heat g (T_piston - T_gallery) leaves the piston, reaches the sump.
        xa, xr, xc = i["piston"], i["gallery_oil"], i["sump_oil"]
        self._bn, self._inl_node, self._inl_ref = bn, inl_node, inl_ref
        self._flat = np.concatenate(
            [
                sa * N + sa, sb * N + sb, sa * N + sb, sb * N + sa,
                ed * N + ed, ed * N + eu,
                bn * N + bn,
                inl_node * N + inl_ref,
                np.array([xa * N + xa, xa * N + xr, xc * N + xa, xc * N + xr]),
                np.arange(N) * (N + 1),  # C / dt on the diagonal
            ]
        )  # fmt: skip
        self._nn = N * N
        fr = np.zeros(N)
        for name, share in FRICTION_SHARES.items():
            fr[i[name]] = share
        self._friction_shares = fr
        self._engine_coolant = np.array([i[n] for n in ENGINE_COOLANT])
        self._cp_path = np.array([COOLANT_CP_J_PER_KGK] * 5 + [OIL_CP_J_PER_KGK] * 3)

    def simulate(self, inputs: PlantInputs, initial: PlantState | None = None) -> PlantTrace:
        """Run the plant over the inputs' grid from ``initial`` (default: soaked at ambient)."""
        t = inputs.time_s
        if len(t) < 2:
            raise ValueError("the plant needs at least two grid times")
        dt = float(t[1] - t[0])
        if not np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-9):
            raise ValueError("the plant's inputs must lie on a uniform grid")
        geo, p, lay = self.geometry, self.params, self.layout
        op = operating_points(
            geo,
            inputs.engine_speed_rad_s,
            inputs.bmep_Pa,
            inputs.engine_running,
            inputs.fuel_cut_off,
            inputs.ambient_K,
        )
        # Everything that depends on the operating point only, for all steps at once.
        running = inputs.engine_running > 0.5
        g_gas_all = op.gas_htc_W_per_m2K[:, None] * self._gas_area[None, :]
        t_gas_all = op.gas_K[:, None] + self._gas_dt[None, :]
        g_port_all = op.port_htc_W_per_m2K * running
        g_ports_all = np.stack(
            [g_port_all * lay.port_area_m2, g_port_all * lay.valve_port_area_m2], axis=1
        )
        q_fric_warm = (
            op.fmep_warm_Pa * geo.displacement_m3 / (4 * math.pi) * (inputs.engine_speed_rad_s)
        )
        state = initial or PlantState.soaked(float(inputs.ambient_K[0]))
        T = np.array(state.temps_K, dtype=np.float64)
        T0 = T.copy()
        pellet, lift, fan_on = state.pellet_K, state.lift, state.fan_on
        steps = len(t) - 1
        out_T = np.empty((steps + 1, N))
        out_T[0] = T
        out_lift, out_fan = np.empty(steps + 1), np.empty(steps + 1)
        out_m, out_sat = np.empty(steps + 1), np.empty(steps + 1)
        out_lift[0], out_fan[0] = lift, fan_on
        ledger = dict.fromkeys(LEDGER, 0.0)
        c_dt = self.capacity / dt
        i = IDX
        i_out, i_pump, i_dead, i_main2 = i["outlet"], i["pump"], i["head_dead"], i["head_main_2"]
        i_gal, i_sump = i["gallery_oil"], i["sump_oil"]
        area, share, flow_area, dh, length = self._film
        dead = share <= 0
        fm, ff = self._film_metal, self._film_fluid
        n_out = len(self._outer_area)
        t_b = np.empty(self._n_gas + 2 + n_out)
        g_b = np.empty_like(t_b)
        bn, inl_ref, inl_node = self._bn, self._inl_ref, self._inl_node
        hose_g, radnat_g = self._hose_g, self._radnat_g
        rad_prev_W = 0.0
        out_m[0] = out_sat[0] = math.nan
        refresh = max(1, round(REFRESH_S / dt))
        ones_seg = np.ones(RADIATOR_SEGMENTS)
        t_sat, g_sym, m_ex, visc = math.nan, np.zeros(0), 0.0, 1.0
        for k in range(steps):
            n = float(inputs.engine_speed_rad_s[k])
            amb = float(inputs.ambient_K[k])
            v = float(inputs.vehicle_speed_m_s[k])
            flows = comp.coolant_flows(n, lift, p)
            if flows["main"] <= 0.0:
                m_ts = comp.thermosiphon_kg_s(T[i_out], T[i_pump])
                flows = dict.fromkeys(flows, 0.0) | {"main": m_ts, "bypass": m_ts}
            m_main = flows["main"]
            m_oil = comp.oil_flow_kg_s(n, p, OIL_DENSITY_KG_M3)
            rho_air = AMBIENT_PRESSURE_PA / (AIR_R_J_PER_KGK * amb)
            m_air = comp.radiator_air_kg_s(v, fan_on, rho_air, p)
            underhood = amb + min(20.0, 0.3 * rad_prev_W / (m_air * AIR_CP_J_PER_KGK))
            if k % refresh == 0:  # the slow coefficients: films, oil links, saturation
                p_sys = comp.system_pressure_Pa(
                    float(T[self._engine_coolant].mean()), AMBIENT_PRESSURE_PA, p
                )
                t_sat = float(saturation_temperature_K(p_sys))
                # Dead zone: a share of the head flow recirculates through it, plus buoyant exchange
                # through its ~2 cm2 opening over 3 cm of height.
                d_t = abs(T[i_dead] - T[i_main2])
                m_ex = (
                    0.03 * m_main
                    + 2e-4
                    + COOLANT_DENSITY_KG_M3 * 2e-4 * 0.3 * math.sqrt(9.81 * 6.5e-4 * d_t * 0.03)
                )
                m_film = np.where(dead, m_ex, share * m_main)
                g_film = area * film_htc_W_per_m2K(
                    m_film, T[fm], T[ff], flow_area, dh, length, t_sat
                )
                oil_r = m_oil / _OIL_REF_KG_S
                visc = _NU_OIL_REF / oil_nu_scalar_m2_s(T[i_gal])
                splash = (n / _N_REF) ** 0.7
                h_sump = (
                    0.664
                    * math.sqrt(0.03 + 0.1 * n / _N_REF)
                    * 0.3**-0.5
                    * (oil_nu_scalar_m2_s(T[i_sump]) ** (-1 / 6))
                    * _OIL_PR_FACTOR
                )
                ha_o = 400.0 * oil_r**0.5 * visc**0.35
                ha_w = 800.0 * (m_main / 1.2) ** 0.8 + 10.0
                g_sym = np.concatenate(
                    (
                        g_film,
                        (
                            5.0 + 40.0 * oil_r**0.6,
                            8.0 + 25.0 * oil_r**0.6,
                            6.0 + 20.0 * splash,
                            0.25 * max(h_sump, 2.0 * OIL_K_W_PER_MK / 0.3),
                            3.0 + 15.0 * splash,
                            1.0 / (1.0 / max(ha_o, 1e-6) + 1.0 / ha_w),
                            m_ex * COOLANT_CP_J_PER_KGK,
                        ),
                    )
                )
            path_m = np.array(
                (
                    m_main, flows["radiator"], flows["bypass"], flows["heater"], flows["degas"],
                    m_oil, 0.8 * m_oil, 0.2 * m_oil,
                )
            )  # fmt: skip
            w_adv = (path_m * self._cp_path)[self._edge_path]
            v_uh = p.underhood_air_factor * v + 1.0 * fan_on
            ng = self._n_gas
            g_b[:ng] = g_gas_all[k]
            g_b[ng : ng + 2] = g_ports_all[k]
            g_b[ng + 2 :] = self._outer_area * (9.0 + p.outer_forced_coeff * max(v_uh, 0.0) ** 0.8)
            t_b[:ng] = t_gas_all[k]
            t_b[ng : ng + 2] = op.exhaust_K[k]
            t_b[ng + 2 :] = underhood
            g_seg = comp.radiator_segment_W_per_K(
                flows["radiator"], m_air, rho_air, p, RADIATOR_SEGMENTS
            )
            g_jet = 0.25 * m_oil * OIL_CP_J_PER_KGK * 0.2
            weights = np.concatenate(
                (
                    g_sym, g_sym, -g_sym, -g_sym,
                    w_adv, -w_adv,
                    g_b,
                    g_seg * ones_seg,
                    (g_jet, -g_jet, -g_jet, g_jet),
                    c_dt,
                )
            )  # fmt: skip
            a_mat = np.bincount(self._flat, weights, self._nn).reshape(N, N)
            a_mat += self._l_static
            rhs = c_dt * T + hose_g * underhood + radnat_g * amb
            rhs += np.bincount(bn, g_b * t_b, N)  # bn repeats a node (valves: gas, port)
            rhs[inl_node] += g_seg * amb
            # Friction: warm FMEP, its hydrodynamic part scaled with the gallery oil viscosity.
            cold = min(visc**-COLD_EXPONENT, COLD_CAP)
            q_fric = float(q_fric_warm[k]) * (1.0 - HYDRODYNAMIC + HYDRODYNAMIC * cold)
            rhs += self._friction_shares * q_fric
            terms: tuple[Term, ...] = ()
            if self.effects:
                ctx = StepContext(
                    T, n, float(inputs.bmep_Pa[k]), bool(op.firing[k]), v, amb, underhood,
                    float(op.exhaust_K[k]), float(op.mdot_air_kg_s[k]), flows,
                    float(inputs.wheel_power_W[k]),
                )  # fmt: skip
                terms = tuple(term for e in self.effects for term in e.terms(ctx))
                for term in terms:
                    _apply(term, a_mat, rhs)
            _, _, T1, info = dgesv(a_mat, rhs, overwrite_a=1, overwrite_b=0)
            if info != 0:
                raise FloatingPointError(f"plant step {k}: singular system (LAPACK info {info})")
            # The ledger at T1: exact for the implicit step.
            q_b = g_b * (t_b - T1[bn])
            q_rad = g_seg * float((amb - T1[inl_ref]).sum())
            q_rad += float(radnat_g @ (amb - T1))
            ledger["gas"] += float(q_b[:ng].sum()) * dt
            ledger["port"] += float(q_b[ng : ng + 2].sum()) * dt
            ledger["underhood"] += (
                float(q_b[ng + 2 :].sum()) + float(hose_g @ (underhood - T1))
            ) * dt
            ledger["radiator"] += q_rad * dt
            ledger["friction"] += q_fric * dt
            for term in terms:
                _book(term, T1, dt, ledger)
            rad_prev_W = -q_rad
            T = T1
            pellet, lift = comp.wax_step(pellet, lift, T[i_out], m_main, dt, p)
            if T[i_out] >= p.fan_on_K:
                fan_on = True
            elif T[i_out] <= p.fan_off_K:
                fan_on = False
            out_T[k + 1] = T
            out_lift[k + 1], out_fan[k + 1] = lift, fan_on
            out_m[k], out_sat[k] = m_main, t_sat
        out_m[-1], out_sat[-1] = out_m[-2], out_sat[-2]
        return PlantTrace(
            time_s=t,
            temps_K=out_T,
            lift=out_lift,
            fan_on=out_fan,
            mdot_coolant_kg_s=out_m,
            saturation_K=out_sat,
            inputs=inputs,
            op=op,
            energy_J=ledger,
            stored_J=float(self.capacity @ (T - T0)),
            final=PlantState(T.copy(), pellet, lift, fan_on),
            capacity_J_per_K=self.capacity,
        )


def _apply(term: Term, a_mat: FloatArray, rhs: FloatArray) -> None:
    kind, node, other, g, temp = term.kind, term.node, term.other, term.g, term.temp_K
    if kind == "boundary":
        a_mat[node, node] += g
        rhs[node] += g * temp
    elif kind == "inlet":
        a_mat[node, other] += g
        rhs[node] += g * temp
    elif kind == "link":
        a_mat[node, node] += g
        a_mat[other, other] += g
        a_mat[node, other] -= g
        a_mat[other, node] -= g
    elif kind == "source":
        rhs[node] += g
    else:
        raise ValueError(f"unknown term kind {kind!r}")


def _book(term: Term, T1: FloatArray, dt: float, ledger: dict[str, float]) -> None:
    if term.kind == "boundary":
        q = term.g * (term.temp_K - T1[term.node])
    elif term.kind == "inlet":
        q = term.g * (term.temp_K - T1[term.other])
    elif term.kind == "source":
        q = term.g
    else:
        return
    ledger[term.key] = ledger.get(term.key, 0.0) + q * dt
