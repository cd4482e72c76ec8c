/*
 * Heater safety that does not depend on the host (firmware/README.md, "Safety").
 *
 * Portable C99: the AVR firmware calls it from its main loop, the host tests compile it with
 * gcc and drive it against its Python mirror (core/mcu_emulator.py: FirmwareSafety), so the
 * two must stay identical. Time is a free-running millisecond counter (wraps at 2^32).
 */
#ifndef SAFETY_H
#define SAFETY_H

#include <stdint.h>
#include "bsp_protocol.h"

#define SAFETY_POT_DEBOUNCE 3          /* consecutive out-of-range pot samples to trip */

struct safety {
    struct bsp_config cfg;
    uint8_t enabled;
    uint8_t faults;                    /* BSP_FAULT_* bits */
    uint16_t duty_cmd;                 /* last accepted command, counts of 10000 */
    uint32_t last_cmd_ms;              /* time of the last valid SET_DUTY (or enable/clear) */
    uint32_t thermal_acc;              /* leaky integral of applied duty, counts x ms */
    uint8_t pot_low;                   /* consecutive samples below pot_open_below */
    uint8_t pot_high;                  /* consecutive samples above pot_shorted_above */
};

/* Boot values of the configuration (PROTOCOL.md, SET_CONFIG). */
void safety_default_config(struct bsp_config *c);

/* BSP_OK if every field is in range, else BSP_INVALID_VALUE. */
uint8_t safety_config_valid(const struct bsp_config *c);

/* Start disabled, with the default config; after a reset, latch RESET_BROWN_OUT. */
void safety_init(struct safety *s, uint8_t after_reset);

/* Apply a new config atomically if valid; return the Ack result. */
uint8_t safety_configure(struct safety *s, const struct bsp_config *c);

/* Enable (refused with BSP_FAULT_ACTIVE while a latched fault is present) or disable. */
uint8_t safety_set_enabled(struct safety *s, uint8_t enable, uint32_t now_ms);

/* A heater command; return 1 if it was accepted (in range), which feeds the watchdog. */
uint8_t safety_command(struct safety *s, uint16_t duty_counts, uint32_t now_ms);

/* Clear the latched faults in mask whose cause is gone; BSP_OK or BSP_FAULT_PERSISTS. */
uint8_t safety_clear(struct safety *s, uint8_t mask, uint32_t now_ms);

/* One oversampled potentiometer reading, 12-bit counts. */
void safety_pot_sample(struct safety *s, uint16_t counts);

/* Advance one millisecond to now_ms: link watchdog and thermal budget. */
void safety_tick(struct safety *s, uint32_t now_ms);

/* Duty to apply now (counts of 10000): 0 unless enabled and free of latched faults. */
uint16_t safety_output(const struct safety *s);

/* Thermal integral as a fraction of the budget, counts of 10000 (saturates). */
uint16_t safety_thermal_load(const struct safety *s);

#endif /* SAFETY_H */
