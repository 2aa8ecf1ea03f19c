"""The engine's gas side, from its physical description: combustion, friction, air, exhaust.

Everything here is a function of the operating point only (engine speed, BMEP, running, fuel
cut, ambient), evaluated for a whole trace at once; the wall temperatures enter later, through
the conductances gas -> wall that the plant integrates implicitly.

- Indicated work: IMEP = BMEP + FMEP; fuel power = indicated power / eta_i, with eta_i falling
  at light load and off the mid-speed optimum (a Willans-type behaviour, peak 0.45 for a
  common-rail DI diesel; ~0.36 at idle).
- Friction: a Chen-Flynn-type FMEP = a + b p_max + c S_p + d S_p^2 (warm), its hydrodynamic
  part scaled with oil viscosity in the plant (the gallery oil is a state).
- Gas-side heat transfer: Woschni's correlation, cycle-averaged,
  h = C 3.26 B^-0.2 p^0.8 T^-0.55 w^0.8 (p kPa, T K, w m/s), with a load-dependent effective
  pressure (compression pressure from boost and compression ratio, plus IMEP) and an effective
  gas temperature rising with the equivalence ratio; w = 2.28 S_p + a combustion term in IMEP.
  Calibrated so that about 50 % of the fuel energy crosses the walls at idle and 13-15 % at
  rated power (Heywood, Internal Combustion Engine Fundamentals, ch. 12: 12-16 % at rated for
  DI diesels; idle shares of 40-55 % in passenger-car warm-up studies).
- Exhaust: enthalpy balance of the charge; port heat transfer by a cycle-averaged
  Nu = 0.07 Re^0.8 on the port diameter (a time average of Caton and Heywood's 0.258 Re^0.8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vtms_ecu.vehicle import EngineData

from .properties import (
    AIR_R_J_PER_KGK,
    GAS_CP_J_PER_KGK,
    FloatArray,
    gas_conductivity_W_per_mK,
    gas_viscosity_Pa_s,
)

BAR = 1.0e5


@dataclass(frozen=True)
class EngineGeometry:
    """Geometry and fuel of the engine; bore and stroke from displacement and a stroke/bore."""

    cylinders: int
    bore_m: float
    stroke_m: float
    compression_ratio: float
    fuel_lhv_J_per_kg: float
    stoichiometric_afr: float
    rated_speed_rad_s: float
    full_load_bmep_Pa: float
    diesel: bool

    @property
    def displacement_m3(self) -> float:
        return self.cylinders * math.pi / 4 * self.bore_m**2 * self.stroke_m

    @property
    def piston_area_m2(self) -> float:
        """Bore area of all cylinders."""
        return self.cylinders * math.pi / 4 * self.bore_m**2

    @classmethod
    def from_engine(
        cls, engine: EngineData, cylinders: int = 4, stroke_to_bore: float = 1.035
    ) -> EngineGeometry:
        """Bore and stroke that give the displacement; compression ratio by fuel (16 / 10.5)."""
        per_cyl = engine.displacement_m3 / cylinders
        bore = (4 * per_cyl / (math.pi * stroke_to_bore)) ** (1 / 3)
        diesel = engine.fuel == "diesel"
        return cls(
            cylinders=cylinders,
            bore_m=bore,
            stroke_m=bore * stroke_to_bore,
            compression_ratio=16.0 if diesel else 10.5,
            fuel_lhv_J_per_kg=engine.fuel_lhv_J_per_kg,
            stoichiometric_afr=engine.stoichiometric_afr,
            rated_speed_rad_s=engine.rated_speed_rad_s,
            full_load_bmep_Pa=engine.full_load_bmep_Pa,
            diesel=diesel,
        )


# Woschni scale for the cycle average (see the module docstring for the calibration).
WOSCHNI_SCALE = 0.78
ETA_INDICATED_MAX = 0.45
# Warm FMEP [bar] = a + b p_max[bar] + c S_p + d S_p^2 (S_p in m/s): ~1.0 bar at idle,
# ~2.2 bar at 3750 rpm full load for this size (Heywood fig. 13-11 range for DI diesels).
FMEP_COEFFS_BAR = (0.62, 0.0045, 0.08, 0.0012)
HYDRODYNAMIC_SHARE = 0.6  # of FMEP: bearings and skirt films, scaled with oil viscosity


@dataclass(frozen=True)
class OperatingPoints:
    """The gas side along a trace; every array has the trace's length. SI units."""

    piston_speed_m_s: FloatArray
    fmep_warm_Pa: FloatArray
    indicated_W: FloatArray
    fuel_W: FloatArray
    brake_W: FloatArray
    mdot_air_kg_s: FloatArray
    mdot_exhaust_kg_s: FloatArray
    intake_K: FloatArray
    gas_htc_W_per_m2K: FloatArray  # cycle-averaged Woschni coefficient
    gas_K: FloatArray  # effective gas temperature seen by the walls
    exhaust_K: FloatArray
    port_htc_W_per_m2K: FloatArray
    firing: FloatArray  # 1.0 while fuel burns


def operating_points(
    geo: EngineGeometry,
    engine_speed_rad_s: FloatArray,
    bmep_Pa: FloatArray,
    running: FloatArray,
    fuel_cut: FloatArray,
    ambient_K: FloatArray,
) -> OperatingPoints:
    n = np.where(running > 0.5, engine_speed_rad_s, 0.0)
    rev_s = n / (2 * math.pi)
    sp = 2.0 * geo.stroke_m * rev_s
    firing = ((running > 0.5) & (fuel_cut < 0.5)).astype(np.float64)
    load = np.clip(bmep_Pa / geo.full_load_bmep_Pa, 0.0, 1.0)
    spool = np.clip((n - 105.0) / 130.0, 0.0, 1.0)  # turbo boost builds from ~1000 rpm
    p_boost_bar = 1.0 + 1.35 * load**1.2 * spool
    intake_K = ambient_K + 12.0 + 22.0 * load * spool  # after the charge-air cooler
    p_max_bar = p_boost_bar * geo.compression_ratio**1.35 + 2.5 * np.maximum(bmep_Pa / BAR, 0)
    a, b, c, d = FMEP_COEFFS_BAR
    fmep_Pa = (a + b * p_max_bar + c * sp + d * sp**2) * BAR * (running > 0.5)
    imep_Pa = np.where(firing > 0, np.maximum(bmep_Pa + fmep_Pa, 0.0), 0.0)
    vd = geo.displacement_m3
    indicated_W = imep_Pa * vd * rev_s / 2
    speed_penalty = 0.02 * ((n - 2000 * math.pi / 30) / (1000 * math.pi / 30)) ** 2
    eta_i = ETA_INDICATED_MAX * (1 - 0.35 * np.exp(-imep_Pa / (2.5 * BAR))) * (1 - speed_penalty)
    fuel_W = np.where(firing > 0, indicated_W / np.maximum(eta_i, 0.1), 0.0)
    brake_W = bmep_Pa * vd * rev_s / 2
    rho_int = p_boost_bar * BAR / (AIR_R_J_PER_KGK * intake_K)
    mdot_air = 0.9 * rho_int * vd * rev_s / 2
    mdot_fuel = fuel_W / geo.fuel_lhv_J_per_kg
    phi = np.divide(
        mdot_fuel * geo.stoichiometric_afr, mdot_air, out=np.zeros_like(n), where=mdot_air > 0
    )
    gas_K = np.where(firing > 0, intake_K + 280.0 + 780.0 * phi, intake_K + 160.0)
    p_eff_kPa = (p_boost_bar * 0.16 * geo.compression_ratio**1.3 + 0.5 * imep_Pa / BAR) * 100.0
    w = 2.28 * sp + 0.35 * imep_Pa / BAR
    h = (
        WOSCHNI_SCALE
        * 3.26
        * geo.bore_m**-0.2
        * p_eff_kPa**0.8
        * gas_K**-0.55
        * np.maximum(w, 1e-6) ** 0.8
    ) * (running > 0.5)
    # Exhaust: what is neither work nor wall heat leaves with the gas. Wall heat estimated with
    # the walls at 450 K (the exhaust temperature only sets the port's driving temperature).
    wall_area = 2.7 * geo.piston_area_m2
    wall_est_W = np.maximum(h * wall_area * (gas_K - 450.0), 0.0) * firing
    mdot_exh = mdot_air + mdot_fuel
    enthalpy_W = np.maximum(fuel_W - indicated_W - wall_est_W, 0.0)
    exhaust_K = intake_K + np.divide(
        enthalpy_W, mdot_exh * GAS_CP_J_PER_KGK, out=np.zeros_like(n), where=mdot_exh > 0
    )
    exhaust_K = np.where(firing > 0, exhaust_K, intake_K + 40.0)
    port_d = 0.35 * geo.bore_m
    per_port = mdot_exh / geo.cylinders
    re = 4 * per_port / (math.pi * port_d * gas_viscosity_Pa_s(exhaust_K))
    port_h = 0.07 * re**0.8 * gas_conductivity_W_per_mK(exhaust_K) / port_d
    return OperatingPoints(
        piston_speed_m_s=sp,
        fmep_warm_Pa=fmep_Pa,
        indicated_W=indicated_W,
        fuel_W=fuel_W,
        brake_W=brake_W,
        mdot_air_kg_s=mdot_air,
        mdot_exhaust_kg_s=mdot_exh,
        intake_K=intake_K,
        gas_htc_W_per_m2K=h,
        gas_K=gas_K,
        exhaust_K=exhaust_K,
        port_htc_W_per_m2K=port_h,
        firing=firing,
    )
