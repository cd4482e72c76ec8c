/*
 * The device whose heat the firmware budgets, and the hard ceilings that follow from it.
 *
 * Compiled in on purpose: these bound what any host (or anyone else on the serial line) can
 * make the heater do, so no frame can change them. A different wire or tube needs a rebuild.
 * The derivation is in firmware/PROTOCOL.md, "Thermal budget". The budget models the
 * device as the simulator's truth plant does (core/model/truth.py): the wire and the tube are
 * two thermal nodes, and the wire is what must not overheat. The facts and their sources:
 *   wire heat capacity C_w = m_wire c_wire = 63 mg x 837 J/(kg K) = 0.0530 J/K [datasheet]
 *   tube heat capacity C_t = m_tube c_tube = 0.647 g x 1000 J/(kg K) = 0.647 J/K [datasheet]
 *   wire-tube conductance G_wt: CALIBRATED on the paper's Figs. 9 and 10 (README,
 *     "Calibration"), inside the air gap's 0.028 W/K and the PTFE wall's 0.43 W/K
 *   tube-ambient conductance G_ta = h A_s = 121 W/(m^2 K) x 9.98 cm^2 = 0.121 W/K [paper]
 *   resistance R_A: 100 uOhm cm over 200 mm of 0.25 mm wire = 4.07 Ohm [datasheet]
 *     (the hot wire is austenite, so R_A is its resistance when the budget matters; cold and
 *     martensite it takes 25 % more power than counted, while the latent heat the model
 *     leaves out, 1.5 J, cools it by up to 28 K more than that costs)
 * Portable C99, no AVR headers: the host tests compile it too.
 */
#ifndef DEVICE_H
#define DEVICE_H

#include <stdint.h>
#include "board.h"

#define DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K 53000UL        /* C_w, uJ/K */
#define DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K 647000UL       /* C_t, uJ/K */
#define DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K 300000UL    /* G_wt, uW/K */
#define DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K 121000UL      /* G_ta, uW/K */
#define DEVICE_RESISTANCE_MOHM 4074UL                     /* R_A */

/* Link watchdog: no SET_CONFIG may ask for more (the host sends SET_DUTY every 25 ms). */
#define WATCHDOG_CEILING_MS 250u
/* The wire's modelled rise above ambient that trips THERMAL_BUDGET_SPENT, at most: 100 K,
 * in dK (PROTOCOL.md, "Thermal budget", for what it trips and what it lets through). */
#define THERMAL_LIMIT_CEILING_DK 1000u
/* Potentiometer fault thresholds: at least this many counts inside the ADC's rails. An open
 * or shorted wiper reads its rail (0 or 4095), so a threshold at the rail would never trip. */
#define POT_RAIL_MARGIN_COUNTS 4u
/* Heating power, at most: full duty up to 13 V on R_A (the 5-12 V supply range + 8 %). Above
 * it the firmware lowers the duty so that d V^2 / R_A stays at this. */
#define POWER_CEILING_MW 41480UL

/*
 * Fixed-point power: "power units" of 10000/8192 mW, so that duty counts x power units >> 13
 * is uJ per ms without a division. From 12-bit supply counts s (full scale FS mV):
 *   P_full = s^2 FS^2 / (4095^2 R) -> power = ((s^2 >> 8) x POWER_SCALE) >> 8, where
 *   POWER_SCALE = ceil(FS^2 2^16 0.8192 / (4095^2 R_mOhm)) = 638 (rounded up: errs high).
 * Bounds: s^2 >> 8 <= 65504, x 638 < 2^26; power <= 163248; duty x power <= 1.64e9 < 2^31.
 */
#define POWER_FRACTION_BITS 13
#define POWER_SCALE ((uint32_t)(((uint64_t)SUPPLY_FULL_SCALE_MV * SUPPLY_FULL_SCALE_MV \
    * 65536ULL * 8192ULL + 4095ULL * 4095ULL * DEVICE_RESISTANCE_MOHM * 10000ULL - 1ULL) \
    / (4095ULL * 4095ULL * DEVICE_RESISTANCE_MOHM * 10000ULL)))
#define POWER_CEILING_UNITS ((uint32_t)(POWER_CEILING_MW * 8192UL / 10000UL))

/*
 * The two nodes in fixed point, one 1 ms tick at a time (safety.c, safety_tick). Heat E in uJ
 * above ambient, rises in mK, flows in uJ per tick. The scales round hot (rises up, flows
 * down); the shifts truncate by under 1 mK.
 *   wire rise  = ((E_w >> 2) x WIRE_MK_SCALE) >> 14, WIRE_MK_SCALE = ceil(2^16 1000 / C_w) = 1237
 *   tube rise  = ((E_t >> 4) x TUBE_MK_SCALE) >> 12, TUBE_MK_SCALE = ceil(2^16 1000 / C_t) = 102
 *   wire->tube = (|dT| x WIRE_TUBE_SCALE) >> 16,     WIRE_TUBE_SCALE = floor(2^16 G_wt / 1e6)
 *   tube->air  = (rise_t x AMBIENT_SCALE) >> 16,     AMBIENT_SCALE = floor(2^16 G_ta / 1e6)
 * Bounds: the heater is off once the wire's rise reaches the limit, so no rise exceeds the
 * ceiling plus one tick at POWER_CEILING (0.8 K): 101 K. Then E_w <= 5.4e6 uJ, (E_w >> 2) x
 * 1237 < 1.7e9; E_t <= 6.6e7 uJ, (E_t >> 4) x 102 < 4.2e8; |dT| <= 101000 mK, and
 * WIRE_TUBE_SCALE <= 28180 for any G_wt up to the PTFE wall's 0.43 W/K: < 2.9e9. All < 2^32.
 */
#define WIRE_MK_SCALE ((uint32_t)((65536000ULL + DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K - 1ULL) \
    / DEVICE_WIRE_HEAT_CAPACITY_UJ_PER_K))
#define TUBE_MK_SCALE ((uint32_t)((65536000ULL + DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K - 1ULL) \
    / DEVICE_TUBE_HEAT_CAPACITY_UJ_PER_K))
#define WIRE_TUBE_SCALE ((uint32_t)(65536ULL * DEVICE_WIRE_TUBE_CONDUCTANCE_UW_PER_K / 1000000ULL))
#define AMBIENT_SCALE ((uint32_t)(65536ULL * DEVICE_AMBIENT_CONDUCTANCE_UW_PER_K / 1000000ULL))

#endif /* DEVICE_H */
