/*
 * Heater safety that does not depend on the host (firmware/README.md, "Safety").
 *
 * Portable C99: the AVR firmware calls it from its main loop, the host tests compile it with
 * gcc and drive it against its Python mirror (core/link/mcu_emulator.py: FirmwareSafety), so the
 * two must stay identical. Time is a free-running millisecond counter (wraps at 2^32). The
 * ceilings that no SET_CONFIG can raise, and the device facts behind them, are in device.h.
 */
#ifndef SAFETY_H
#define SAFETY_H

#include <stdint.h>
#include "bsp_protocol.h"
#include "device.h"

#define SAFETY_POT_DEBOUNCE 3          /* consecutive out-of-range pot samples to trip */

struct safety {
    struct bsp_config cfg;
    uint8_t enabled;
    uint8_t faults;                    /* BSP_FAULT_* bits */
    uint16_t duty_cmd;                 /* last accepted command, counts of 10000 */
    uint16_t duty_ceiling;             /* duty that gives POWER_CEILING at this supply */
    uint32_t power_full;               /* power at full duty, power units (device.h) */
    uint32_t last_cmd_ms;              /* time of the last valid SET_DUTY (or enable/clear) */
    uint32_t heat_wire_uj;             /* heat above ambient in the wire node, uJ */
    uint32_t heat_tube_uj;             /* heat above ambient in the tube node, uJ */
    uint32_t wire_rise_mk;             /* the wire's modelled rise above ambient, mK */
    uint32_t rise_limit_mk;            /* thermal_limit_dk in mK: THERMAL_BUDGET_SPENT at this */
    uint8_t pot_low;                   /* consecutive samples below pot_open_below */
    uint8_t pot_high;                  /* consecutive samples above pot_shorted_above */
};

/* Boot values of the configuration (PROTOCOL.md, SET_CONFIG). */
void safety_default_config(struct bsp_config *c);

/* BSP_OK; BSP_ABOVE_CEILING if a field asks for more than its ceiling; else
 * BSP_INVALID_VALUE if a field is out of range. */
uint8_t safety_config_valid(const struct bsp_config *c);

/* Start disabled, with the default config; after a reset, latch RESET_BROWN_OUT. Until the
 * first supply sample the supply is taken as the ADC's full scale (the worst case). */
void safety_init(struct safety *s, uint8_t after_reset);

/* Apply a new config atomically if valid; return the Ack result. */
uint8_t safety_configure(struct safety *s, const struct bsp_config *c);

/* Enable (refused with BSP_FAULT_ACTIVE while a latched fault is present) or disable. */
uint8_t safety_set_enabled(struct safety *s, uint8_t enable, uint32_t now_ms);

/* Boards of N > 1 channels, where SET_ENABLE is board-wide: enable this channel even with a
 * latched fault (the fault keeps it cut until a clear; the board refuses the enable only
 * while RESET_BROWN_OUT is latched). The watchdog runs from now. */
void safety_enable_latched(struct safety *s, uint32_t now_ms);

/* The board's link watchdog (N > 1): no valid SET_DUTY_N at all for the timeout. Trips
 * WATCHDOG_TRIPPED as the channel's own watchdog would, if it is running. */
void safety_link_lost(struct safety *s);

/* A heater command; return 1 if it was accepted (in range), which feeds the watchdog. */
uint8_t safety_command(struct safety *s, uint16_t duty_counts, uint32_t now_ms);

/* Clear the latched faults in mask whose cause is gone; BSP_OK or BSP_FAULT_PERSISTS. */
uint8_t safety_clear(struct safety *s, uint8_t mask, uint32_t now_ms);

/* One oversampled potentiometer reading, 12-bit counts. */
void safety_pot_sample(struct safety *s, uint16_t counts);

/* One oversampled heater supply reading, 12-bit counts: the power the budget counts. */
void safety_supply_sample(struct safety *s, uint16_t counts);

/* The supply sample src took, for another channel on the same supply: the same as
 * safety_supply_sample(dst, counts) without its division again. */
void safety_supply_copy(struct safety *dst, const struct safety *src);

/* Advance one millisecond to now_ms: thermal budget, then link watchdog. */
void safety_tick(struct safety *s, uint32_t now_ms);

/* Duty to apply now (counts of 10000): 0 unless enabled and free of latched faults. */
uint16_t safety_output(const struct safety *s);

/* The wire's modelled rise as a fraction of the limit in force, counts of 10000 (saturates). */
uint16_t safety_thermal_load(const struct safety *s);

/* The same in FEEDBACK_N's 0..250 (BSP_THERMAL_N_FULL_SCALE): 250 only once spent. */
uint8_t safety_thermal_load_n(const struct safety *s);

#endif /* SAFETY_H */
