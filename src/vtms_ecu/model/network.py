"""The thermal network and its integrator.

For one step the network is linear in the node temperatures: the flows, heat-transfer
coefficients, thermostat opening and heat inputs are evaluated from the inputs and the state
at the start of the step, then

    C dT/dt = -L T + b

is advanced over dt. Node i holds capacity C_i; L collects conduction and convection
(symmetric, zero column sums), advection between coolant volumes (mass-conserving, zero
column sums) and the conductances to the boundaries (ambient air, radiator air and the
combustion gas), and b the boundary temperatures times their conductances plus friction heat.

The integrator is the trapezoidal rule on 2**s sub-steps, composed by repeated squaring of the
one-sub-step propagator (the Pade(1,1) scaling-and-squaring approximation of the matrix
exponential, with the affine term folded into one extra row). s is chosen so that every
sub-step satisfies h * L_ii / C_i <= 1: the propagator is then non-negative with row sums at
most one, so temperatures neither oscillate nor overshoot at any dt, and the error is second
order in h. The heat crossing each boundary is integrated with the same rule, so stored
energy equals heat in minus heat out to round-off.

The step evaluates the physical laws in plain floats (model/laws.py) and hands two weight
vectors to the step operator (model/linalg.py): conductances (W/K, they set L) and sources
(W, they set b). With both pumps standing (engine off) the conductances do not change from
step to step: the operator keeps the propagator and reuses it while they and dt are exactly
equal; only b is then new, and the step costs one matrix-vector product. With a pump running
the step is one direct solve of the augmented system.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from vtms_ecu.model.effects import EffectContext
from vtms_ecu.model.laws import (
    flame_face_split,
    friction_W,
    interp2,
    radiator_conductance_W_per_K,
    thermostat_step,
)
from vtms_ecu.model.linalg import FloatArray, StepOperator, as_pattern_stack
from vtms_ecu.model.params import (
    BLOCK_JACKET,
    BLOCK_LINER,
    BYPASS,
    ENGINE_OUTLET,
    HEAD_JACKET,
    HEATER,
    N_NODES,
    OIL,
    RADIATOR,
    SPLIT_LAW_PRESSURE_OFFSET_PA,
    ThermalParams,
    _vogel,
)

_N = N_NODES
_ONE = N_NODES  # index of the constant row of the augmented state [T; 1]


class Inputs(NamedTuple):
    """Boundary signals for one step, SI units."""

    engine_speed_rad_s: float
    bmep_Pa: float
    vehicle_speed_m_s: float
    temp_ambient_K: float
    engine_running: bool
    coolant_pump_duty: float | None = None  # electric pump 0..1; None: not commanded
    fan_duty: float | None = None  # 0..1; None: the thermostatic fan switch decides


class State(NamedTuple):
    """Everything the network needs to continue: node temperatures and the thermostat.

    `x` is the augmented vector [T_0 .. T_11, 1] the integrator works on; use `temps_K`.
    """

    x: FloatArray
    pellet_K: float
    opening: float
    fan_on: bool = False

    @property
    def temps_K(self) -> FloatArray:
        return self.x[:_N]

    @classmethod
    def from_temps(
        cls, temps_K: FloatArray, pellet_K: float, opening: float, fan_on: bool = False
    ) -> State:
        temps = np.asarray(temps_K, dtype=np.float64)
        if temps.shape != (_N,):
            raise ValueError(f"expected {_N} node temperatures, got shape {temps.shape}")
        return cls(np.append(temps, 1.0), float(pellet_K), float(opening), bool(fan_on))

    @classmethod
    def uniform(cls, temp_K: float) -> State:
        """A soaked engine: every node at one temperature, thermostat closed."""
        return cls.from_temps(np.full(_N, float(temp_K)), temp_K, 0.0, False)


class StepInfo(NamedTuple):
    """What happened during one step; heat flows are step averages [W], energies [J]."""

    mdot_coolant_kg_s: float
    mdot_radiator_kg_s: float
    mdot_bypass_kg_s: float
    mdot_heater_kg_s: float
    mdot_oil_kg_s: float
    mdot_air_kg_s: float
    fan_duty: float
    fuel_power_W: float
    wall_heat_W: float
    friction_heat_W: float
    radiator_heat_W: float
    ambient_heat_W: float
    heat_in_J: float
    rejected_J: float
    stored_J: float
    substeps: int


class Model:
    """The network of one vehicle, precompiled from its parameters.

    `step` is pure: its result depends on its arguments only. With both pumps standing the
    step operator keeps the discretised propagator and reuses it while the conductances and dt
    are exactly the same (model/linalg.py); that changes the time a step takes, never its
    result. With a pump running the step is solved directly.
    """

    def __init__(self, params: ThermalParams) -> None:
        self.params = params
        p = params
        n1 = _N + 1
        c = np.array(p.capacity_J_per_K, dtype=np.float64)
        amb = np.array(p.ambient_W_per_K, dtype=np.float64)
        diag = np.arange(_N)

        def blank() -> FloatArray:
            return np.zeros((n1, n1))

        # Conductance patterns (n x n block of L), weights in W/K, in this order:
        # [conduction + ambient losses (weight 1), convective links, advection paths (mdot*cp),
        # radiator-to-air]; then the effects' blocks.
        base = blank()
        for a, b, g in p.conduction:
            _laplace(base, a, b, g)
        base[diag, diag] += amb
        conductance = [base]
        for link in p.convection:
            m = blank()
            _laplace(m, link.node_a, link.node_b, 1.0)
            conductance.append(m)
        for edges in (
            ((BLOCK_JACKET, HEAD_JACKET), (HEAD_JACKET, ENGINE_OUTLET)),  # the whole pump flow
            ((ENGINE_OUTLET, RADIATOR), (RADIATOR, BLOCK_JACKET)),
            ((ENGINE_OUTLET, BYPASS), (BYPASS, BLOCK_JACKET)),
            ((ENGINE_OUTLET, HEATER), (HEATER, BLOCK_JACKET)),
        ):
            m = blank()
            for up, down in edges:
                m[down, down] += 1.0
                m[down, up] -= 1.0
            conductance.append(m)
        rad_diag = blank()
        rad_diag[RADIATOR, RADIATOR] = 1.0
        conductance.append(rad_diag)
        # Source patterns (column of the constant), weights in W: [ambient temperature times
        # the losses, radiator air temperature times its conductance, wall heat per split node,
        # friction]; then the effects' columns.
        amb_col = blank()
        amb_col[diag, _ONE] = -amb
        rad_src = blank()
        rad_src[RADIATOR, _ONE] = -1.0
        source = [amb_col, rad_src]
        for node, _ in p.heat_input.split:
            m = blank()
            m[node, _ONE] = -1.0
            source.append(m)
        fric = blank()
        fric[OIL, _ONE] = -p.friction.oil_share
        fric[BLOCK_LINER, _ONE] = -(1.0 - p.friction.oil_share)
        source.append(fric)
        # An effect's pattern may act on the block, the column or both: its weight goes to
        # each part that is not zero.
        # The heat an effect puts into the network over a step is booked by its `heat_role`:
        # a block part with weight w adds -w (1' P) T, integrated by one more integral row
        # (1' P) per block part; a column part adds -w sum(column) (constant over the step).
        self._effects = tuple(e for e in p.effects if e.has_terms)  # model/effects.py
        routes = []
        effect_rows: list[FloatArray] = []
        for effect in self._effects:
            if effect.heat_role not in ("input", "rejected"):
                raise ValueError(f"{effect.name}: heat_role must be 'input' or 'rejected'")
            route = []
            for pattern in effect.patterns():
                block, column = pattern.copy(), np.zeros((n1, n1))
                block[:, _ONE] = 0.0
                column[:_N, _ONE] = pattern[:_N, _ONE]
                to_block, to_column = bool(np.any(block)), bool(np.any(column))
                row = -1
                if to_block:
                    conductance.append(block)
                    row = 2 + len(effect_rows)
                    effect_rows.append(block[:_N, :_N].sum(axis=0))
                if to_column:
                    source.append(column)
                route.append((to_block, to_column, row, -float(column[:_N, _ONE].sum())))
            routes.append((effect, effect.heat_role == "input", tuple(route)))
        self._effect_routes = tuple(routes)
        # Row-scale by 1/C: the patterns then build A = C^-1 L (the constant row stays zero).
        inv_c_aug = 1.0 / np.append(c, 1.0)
        g_stack = as_pattern_stack(conductance, n1) * inv_c_aug[None, :, None]
        s_stack = as_pattern_stack(source, n1) * inv_c_aug[None, :, None]
        self._g_block = g_stack[:, :_N, :_N].copy()
        integral_rows = np.zeros((2 + len(effect_rows), _N))
        integral_rows[0] = amb  # ambient losses: amb . integral(T)
        integral_rows[1, RADIATOR] = 1.0  # radiator node: integral(T_radiator)
        for i, rows_i in enumerate(effect_rows):  # the effects' block parts: (1' P) . integral(T)
            integral_rows[2 + i] = rows_i
        self._op = StepOperator(g_stack, s_stack, integral_rows, c)
        self._c = c
        self._amb_total = float(amb.sum())
        # Convective links: G = floor + coeff * mdot**exponent, one power per (flow, exponent).
        groups: list[tuple[bool, float]] = []
        terms = []
        for lk in p.convection:
            key = (lk.flow == "coolant", lk.exponent)
            if key not in groups:
                groups.append(key)
            terms.append(
                (
                    lk.floor_W_per_K,
                    lk.ref_W_per_K / lk.mdot_ref_kg_s**lk.exponent,
                    groups.index(key),
                )
            )
        self._link_groups = tuple(groups)
        self._link_terms = tuple(terms)
        # The conductance weights with both pumps standing: floors only, no advection, no
        # radiator air link (it needs coolant flow). One list, never changed.
        self._still = [1.0, *(t[0] for t in terms), 0.0, 0.0, 0.0, 0.0, 0.0]
        # The last evaluations of two pure functions of the step, by their exact arguments:
        # the conductance weights of the last flows, the maps at the last operating point.
        self._last_weights: tuple[tuple[float, ...], list[float]] = ((), [])
        self._last_map: tuple[tuple[float, float], float, float, tuple[tuple[int, float], ...]]
        vb, va, vc = _vogel(p.oil)
        fr = p.friction
        self._friction_k = (
            *fr.fmep_coefficients_Pa,
            vb,
            va,
            vc,
            math.exp(va + vb / (fr.reference_oil_K - vc)),
            fr.viscosity_exponent,
            fr.max_cold_factor,
            fr.scale,
            p.displacement_m3,
        )
        rad = p.radiator
        self._radiator_k = (
            p.coolant.cp_J_per_kgK,
            p.air_cp_J_per_kgK,
            rad.ua_air_ref_W_per_K,
            rad.mdot_air_ref_kg_s,
            rad.air_exponent,
            rad.ua_coolant_ref_W_per_K,
            rad.mdot_coolant_ref_kg_s,
            rad.coolant_exponent,
        )
        hi = p.heat_input
        self._wall_map = tuple(
            tuple(f * w for f, w in zip(fr_, wr, strict=True))
            for fr_, wr in zip(hi.fuel_power_W, hi.wall_heat_fraction, strict=True)
        )
        self._gas_split = tuple(hi.split)
        self._no_gas = [0.0] * len(self._gas_split)
        self._last_map = ((math.nan, math.nan), 0.0, 0.0, self._gas_split)
        # The split law (params.SplitLaw) when it moves the split at all; else the fixed split.
        law = hi.split_law
        self._split_law: (
            tuple[tuple[float, float, float, float, float], tuple[tuple[int, float, bool], ...]]
            | None
        )
        self._split_law = None
        if law is not None and (law.speed_exponent != 0.0 or law.load_exponent != 0.0):
            p0 = SPLIT_LAW_PRESSURE_OFFSET_PA
            k = (law.speed_exponent, law.load_exponent, law.speed_ref_rad_s, p0,
                 law.bmep_ref_Pa + p0)  # fmt: skip
            self._split_law = (k, tuple((n, s, n in law.nodes) for n, s in hi.split))
        # The scalars the step needs, flattened once: attribute chains cost more than the
        # arithmetic on this path.
        th, pump, fan = p.thermostat, p.pump, p.fan
        self._k = (
            pump.kind == "electric",
            pump.flow_per_speed_m3_per_rad,
            pump.max_flow_m3_s,
            pump.heater_share,
            p.coolant.density_kg_m3,
            p.coolant.cp_J_per_kgK,
            th.radiator_share_full_open,
            p.oil_pump.flow_per_speed_m3_per_rad,
            p.oil_pump.max_flow_m3_s,
            p.oil.density_kg_m3,
            fan.switch_on_K,
            fan.switch_off_K,
            fan.air_speed_m_s,
            rad.ram_coefficient,
            rad.natural_air_speed_m_s,
            p.air_density_kg_m3 * rad.face_area_m2,
            hi.motoring_bmep_Pa,
            hi.speed_breakpoints_rad_s,
            hi.bmep_breakpoints_Pa,
            hi.fuel_power_W,
            hi.scale / (hi.gas_temperature_K - hi.wall_reference_K),
            hi.gas_temperature_K,
        )
        self._thermostat = th

    @property
    def step_counts(self) -> dict[str, int]:
        """Steps so far by how they were computed: `reused` the last propagator, `rebuilt` it
        (both pumps standing), or solved `direct` (a pump running). A figure, not a result."""
        return self._op.counts()

    @property
    def total_capacity_J_per_K(self) -> float:
        return float(self._c.sum())

    def zero_flow_conductance_W_per_K(self) -> FloatArray:
        """L of C dT/dt = -L (T - T_ambient) with the engine off and both pumps standing [W/K].

        Built from the same patterns as `step` with every flow at zero: conduction, the
        convection floors and the ambient losses; no advection, no radiator air link (it needs
        coolant flow), no heat input. Symmetric, and its row sums are the ambient losses.
        """
        w = np.zeros(self._g_block.shape[0])
        w[: len(self._still)] = self._still
        a = np.tensordot(w, self._g_block, 1)
        lap = self._c[:, None] * a
        symmetric: FloatArray = 0.5 * (lap + lap.T)  # undo the round-off of the 1/C row scaling
        return symmetric

    def stored_energy_J(self, state: State, reference_K: float) -> float:
        """Heat stored in the network above a reference temperature."""
        return float(self._c @ (state.temps_K - reference_K))

    def step(self, state: State, inputs: Inputs, dt_s: float) -> tuple[State, StepInfo]:
        """Advance the network by dt_s with the inputs held over the step."""
        (
            electric,
            k_pump,
            max_pump,
            heater_share,
            rho_c,
            cp_c,
            rad_share,
            k_oil,
            max_oil,
            rho_oil,
            fan_on_K,
            fan_off_K,
            fan_speed,
            ram,
            natural,
            rho_area,
            motoring,
            speed_bp,
            bmep_bp,
            fuel_map,
            gas_coeff,
            t_gas,
        ) = self._k
        temps = state.x.tolist()
        del temps[_ONE]
        t_out = temps[ENGINE_OUTLET]
        t_amb = inputs.temp_ambient_K
        speed = inputs.engine_speed_rad_s
        running = inputs.engine_running and speed > 0.0

        # Coolant pump and the thermostat's split of its flow.
        if electric:
            duty = inputs.coolant_pump_duty
            vdot = max_pump * min(max(duty, 0.0), 1.0) if duty is not None else 0.0
        else:
            vdot = min(k_pump * speed, max_pump) if running else 0.0
        m_pump = vdot * rho_c
        pellet, opening = thermostat_step(
            state.pellet_K, state.opening, t_out, dt_s, self._thermostat
        )
        m_heater = heater_share * m_pump
        m_main = m_pump - m_heater
        m_rad = opening * rad_share * m_main
        m_byp = m_main - m_rad
        m_oil = min(k_oil * speed, max_oil) * rho_oil if running else 0.0

        # Radiator: air from ram pressure, natural draught and the fan; epsilon-NTU.
        fan_on = state.fan_on
        if inputs.fan_duty is None:
            fan_on = t_out >= fan_on_K or (fan_on and t_out > fan_off_K)
            fan_duty = 1.0 if fan_on else 0.0
        else:
            fan_duty = min(max(inputs.fan_duty, 0.0), 1.0)
        v_vehicle = inputs.vehicle_speed_m_s
        m_air = rho_area * (
            ram * (v_vehicle if v_vehicle > 0.0 else 0.0) + natural + fan_duty * fan_speed
        )
        g_rad = radiator_conductance_W_per_K(self._radiator_k, m_rad, m_air) if m_rad > 0.0 else 0.0

        # Conductance weights (W/K, they set L): a function of these four flows alone, so the
        # same flows give the same list (kept from the last step that had them).
        if m_pump > 0.0 or m_oil > 0.0:
            flows = (m_pump, m_oil, m_rad, g_rad)
            last_flows, cw = self._last_weights
            if flows != last_flows:
                powers = []
                for on_coolant, exponent in self._link_groups:
                    mdot = m_pump if on_coolant else m_oil
                    powers.append(mdot**exponent if mdot > 0.0 else 0.0)
                cw = [1.0]
                cw += [floor + coeff * powers[g] for floor, coeff, g in self._link_terms]
                cw += (m_pump * cp_c, m_rad * cp_c, m_byp * cp_c, m_heater * cp_c, g_rad)
                self._last_weights = (flows, cw)
        else:
            cw = self._still
        # Source weights (W): boundary temperatures times conductances, then heat inputs. Wall
        # heat from the maps, driven by the gas-wall temperature difference at the start of the
        # step (explicit: the gas-side conductance is far below the wall's C/dt).
        sw = [t_amb, g_rad * t_amb]
        fuel = 0.0
        wall_W = 0.0
        if running and inputs.bmep_Pa > motoring:
            point = (speed, inputs.bmep_Pa)
            last_point, fuel, wall, split = self._last_map
            if point != last_point:
                fuel, wall = interp2(speed_bp, bmep_bp, fuel_map, self._wall_map, *point)
                law = self._split_law
                if law is not None:
                    split = flame_face_split(law[0], law[1], *point)
                self._last_map = (point, fuel, wall, split)
            g_gas = gas_coeff * wall
            for node, share in split:
                q = g_gas * share * (t_gas - temps[node])
                sw.append(q)
                wall_W += q
        else:
            sw += self._no_gas
        friction = friction_W(self._friction_k, speed, temps[OIL]) if running else 0.0
        sw.append(friction)
        effect_weights: list[tuple[float, tuple[bool, bool, int, float]]] = []
        if self._effects:
            ctx = EffectContext(
                temps, t_amb, v_vehicle, speed, inputs.bmep_Pa, fuel, friction, m_pump,
                m_heater * cp_c, opening, g_rad, fan_duty,
            )  # fmt: skip
            cw = list(cw)
            for effect, _, route in self._effect_routes:
                for value, part in zip(effect.weights(ctx, effect.values), route, strict=True):
                    effect_weights.append((value, part))
                    if part[0]:
                        cw.append(value)
                    if part[1]:
                        sw.append(value)

        # With both pumps standing the conductances stay the same from step to step: build
        # the propagator once and reuse it. Running, they follow the engine speed, which real
        # inputs hardly ever repeat exactly: solve the step directly (cheaper than a rebuild).
        # The choice depends on the arguments only, so the step stays a pure function.
        if m_pump > 0.0 or m_oil > 0.0:
            x1, integrals, energy_1, energy_0, substeps = self._op.direct(state.x, cw, sw, dt_s)
        else:
            x1, integrals, energy_1, energy_0, substeps = self._op.step(temps, cw, sw, dt_s)
        radiator_J = g_rad * (integrals[1] - t_amb * dt_s)
        ambient_J = integrals[0] - self._amb_total * t_amb * dt_s
        heat_in_J = (wall_W + friction) * dt_s
        rejected_J = radiator_J + ambient_J
        if effect_weights:
            effects_in_J, effects_out_J = self._effect_heat_J(effect_weights, integrals, dt_s)
            heat_in_J += effects_in_J
            rejected_J += effects_out_J
        info = StepInfo(
            m_pump,
            m_rad,
            m_byp,
            m_heater,
            m_oil,
            m_air,
            fan_duty,
            fuel,
            wall_W,
            friction,
            radiator_J / dt_s,
            ambient_J / dt_s,
            heat_in_J,
            rejected_J,
            energy_1 - energy_0,
            substeps,
        )
        return State(x1, pellet, opening, fan_on), info

    def _effect_heat_J(
        self,
        effect_weights: list[tuple[float, tuple[bool, bool, int, float]]],
        integrals: list[float],
        dt_s: float,
    ) -> tuple[float, float]:
        """The effects' heat over a step: (booked as input, booked as rejected) [J].

        `effect_weights` are the weights of the effects' parts in `_effect_routes` order.
        """
        heat_in = rejected = 0.0
        parts = iter(effect_weights)
        for _effect, is_input, route in self._effect_routes:
            into_J = 0.0  # heat this effect put into the network
            for _ in route:
                w, (_, to_column, row, column_sum) = next(parts)
                if row >= 0:
                    into_J -= w * integrals[row]
                if to_column:
                    into_J += w * column_sum * dt_s
            if is_input:
                heat_in += into_J
            else:
                rejected -= into_J
        return heat_in, rejected

    def friction_power_W(self, speed_rad_s: float, temp_oil_K: float) -> float:
        """Friction heat: FMEP(speed) at warm oil, raised by the oil's viscosity when cold."""
        return friction_W(self._friction_k, speed_rad_s, temp_oil_K)


def _laplace(m: FloatArray, a: int, b: int, g: float) -> None:
    m[a, a] += g
    m[b, b] += g
    m[a, b] -= g
    m[b, a] -= g
