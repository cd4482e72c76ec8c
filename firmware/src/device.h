/*
 * The device whose heat the firmware budgets, and the hard ceilings that follow from it.
 *
 * Compiled in on purpose: these bound what any host (or anyone else on the serial line) can
 * make the heater do, so no frame can change them. A different wire or tube needs a rebuild.
 * The derivation is in firmware/PROTOCOL.md, "Thermal budget"; the facts and their sources:
 *   heat capacity C = m_tube c_tube + m_wire c_wire = 0.65 + 0.053 J/K   [derived]
 *   conductance G = h A_s = 121 W/(m^2 K) x 9.98 cm^2 = 0.121 W/K        [paper], [derived]
 *   time constant tau = C / G = 5.81 s                                   [derived]
 *   resistance, martensite: 80 uOhm cm over 200 mm of 0.25 mm wire = 3.26 Ohm [datasheet]
 *     (the lower of the two, so the larger power: the budget errs towards tripping)
 * Portable C99, no AVR headers: the host tests compile it too.
 */
#ifndef DEVICE_H
#define DEVICE_H

#include <stdint.h>
#include "board.h"

#define DEVICE_HEAT_CAPACITY_UJ_PER_K 703000UL  /* C, uJ/K */
#define DEVICE_TAU_MS 5810UL                    /* C / G */
#define DEVICE_RESISTANCE_MOHM 3260UL           /* R_M */

/* Link watchdog: no SET_CONFIG may ask for more (the host sends SET_DUTY every 25 ms). */
#define WATCHDOG_CEILING_MS 250u
/* Stored heat above ambient that trips THERMAL_BUDGET_SPENT, at most: 115 K of rise, in dK.
 * Full power held trips at any supply above 6.73 V; the controller's moves peak at 87 K. */
#define THERMAL_LIMIT_CEILING_DK 1150u
/* Potentiometer fault thresholds: at least this many counts inside the ADC's rails. An open
 * or shorted wiper reads its rail (0 or 4095), so a threshold at the rail would never trip. */
#define POT_RAIL_MARGIN_COUNTS 4u
/* Heating power, at most: full duty up to 13 V on R_M (the 5-12 V supply range + 8 %). Above
 * it the firmware lowers the duty so that d V^2 / R_M stays at this. */
#define POWER_CEILING_MW 51840UL

/*
 * Fixed-point power: "power units" of 10000/8192 mW, so that duty counts x power units >> 13
 * is uJ per ms without a division. From 12-bit supply counts s (full scale FS mV):
 *   P_full = s^2 FS^2 / (4095^2 R) -> power = ((s^2 >> 8) x POWER_SCALE) >> 8, where
 *   POWER_SCALE = ceil(FS^2 2^16 0.8192 / (4095^2 R_mOhm)) = 798 (rounded up: errs high).
 * Bounds: s^2 >> 8 <= 65504, x 798 < 2^26; power <= 204187; duty x power <= 2.05e9 < 2^31.
 */
#define POWER_FRACTION_BITS 13
#define POWER_SCALE ((uint32_t)(((uint64_t)SUPPLY_FULL_SCALE_MV * SUPPLY_FULL_SCALE_MV \
    * 65536ULL * 8192ULL + 4095ULL * 4095ULL * DEVICE_RESISTANCE_MOHM * 10000ULL - 1ULL) \
    / (4095ULL * 4095ULL * DEVICE_RESISTANCE_MOHM * 10000ULL)))
#define POWER_CEILING_UNITS ((uint32_t)(POWER_CEILING_MW * 8192UL / 10000UL))

/*
 * Leak of the stored heat per 1 ms tick, E / tau, as a multiply and shifts:
 *   leak = ((E >> 8) x LEAK_SCALE) >> 16, LEAK_SCALE = floor(2^24 / tau_ms) = 2887
 * (rounded down: it leaks a little less than the device sheds, 5.811 s instead of 5.810 s).
 * Bound: E <= limit + one tick of POWER_CEILING < 8.1e7 uJ, so (E >> 8) x 2887 < 9.2e8.
 * Below 5888 uJ (0.01 % of the limit) the leak rounds to 0.
 */
#define LEAK_SCALE ((uint32_t)(16777216UL / DEVICE_TAU_MS))

#endif /* DEVICE_H */
