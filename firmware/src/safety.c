/* Heater safety (see safety.h). Every rule here has a twin in FirmwareSafety (Python). */
#include "safety.h"

void safety_default_config(struct bsp_config *c)
{
    /* Boot at the ceilings for the heat (they are safe on their own) and at 100 ms for the
     * watchdog: four of the host's 25 ms keepalives, a hung host cuts within 0.1 s. */
    c->watchdog_timeout_ms = 100;
    c->duty_cap_counts = BSP_DUTY_FULL_SCALE;
    c->thermal_limit_dk = THERMAL_LIMIT_CEILING_DK;
    c->feedback_rate_hz = 200;
    c->pot_open_below = 16;
    c->pot_shorted_above = 4079;
}

uint8_t safety_config_valid(const struct bsp_config *c)
{
    if (c->watchdog_timeout_ms > WATCHDOG_CEILING_MS
        || c->thermal_limit_dk > THERMAL_LIMIT_CEILING_DK
        || c->pot_open_below < POT_RAIL_MARGIN_COUNTS
        || c->pot_shorted_above > BSP_ADC_FULL_SCALE - POT_RAIL_MARGIN_COUNTS) {
        return BSP_ABOVE_CEILING;
    }
    if (c->watchdog_timeout_ms < 10
        || c->duty_cap_counts > BSP_DUTY_FULL_SCALE
        || c->thermal_limit_dk < 10
        || c->feedback_rate_hz < 10 || c->feedback_rate_hz > 200
        || c->pot_open_below > BSP_ADC_FULL_SCALE || c->pot_shorted_above > BSP_ADC_FULL_SCALE
        || c->pot_open_below >= c->pot_shorted_above) {
        return BSP_INVALID_VALUE;
    }
    return BSP_OK;
}

static uint16_t duty_limit(const struct safety *s)
{
    return s->cfg.duty_cap_counts < s->duty_ceiling ? s->cfg.duty_cap_counts : s->duty_ceiling;
}

static void update_capped(struct safety *s)
{
    if (s->duty_cmd > duty_limit(s)) {
        s->faults |= BSP_FAULT_DUTY_CAPPED;
    } else {
        s->faults &= (uint8_t)~BSP_FAULT_DUTY_CAPPED;
    }
}

static void trip(struct safety *s, uint8_t fault)
{
    s->faults |= fault;
    s->duty_cmd = 0;            /* a stale command must not come back after a clear */
    update_capped(s);
}

static void apply_config(struct safety *s, const struct bsp_config *c)
{
    s->cfg = *c;
    s->rise_limit_mk = (uint32_t)c->thermal_limit_dk * 100u;
    update_capped(s);
}

void safety_init(struct safety *s, uint8_t after_reset)
{
    struct bsp_config c;
    s->enabled = 0;
    s->faults = after_reset ? BSP_FAULT_RESET_BROWN_OUT : 0;
    s->duty_cmd = 0;
    s->last_cmd_ms = 0;
    s->heat_wire_uj = 0;
    s->heat_tube_uj = 0;
    s->wire_rise_mk = 0;
    s->pot_low = 0;
    s->pot_high = 0;
    s->duty_ceiling = BSP_DUTY_FULL_SCALE;
    safety_default_config(&c);
    apply_config(s, &c);
    safety_supply_sample(s, BSP_ADC_FULL_SCALE);
}

uint8_t safety_configure(struct safety *s, const struct bsp_config *c)
{
    uint8_t result = safety_config_valid(c);
    if (result == BSP_OK) {
        apply_config(s, c);
    }
    return result;
}

uint8_t safety_set_enabled(struct safety *s, uint8_t enable, uint32_t now_ms)
{
    s->duty_cmd = 0;
    update_capped(s);
    if (!enable) {
        s->enabled = 0;
        return BSP_OK;
    }
    if (s->faults & BSP_FAULTS_LATCHED) {
        s->enabled = 0;
        return BSP_FAULT_ACTIVE;
    }
    s->enabled = 1;
    s->last_cmd_ms = now_ms;    /* the watchdog runs from the moment of enabling */
    return BSP_OK;
}

void safety_enable_latched(struct safety *s, uint32_t now_ms)
{
    s->duty_cmd = 0;
    update_capped(s);
    s->enabled = 1;
    s->last_cmd_ms = now_ms;
}

void safety_link_lost(struct safety *s)
{
    if (s->enabled && !(s->faults & BSP_FAULTS_LATCHED)) {
        trip(s, BSP_FAULT_WATCHDOG_TRIPPED);
    }
}

uint8_t safety_command(struct safety *s, uint16_t duty_counts, uint32_t now_ms)
{
    if (duty_counts > BSP_DUTY_FULL_SCALE) {
        return 0;
    }
    s->last_cmd_ms = now_ms;
    if (s->enabled && !(s->faults & BSP_FAULTS_LATCHED)) {
        s->duty_cmd = duty_counts;
    } else {
        s->duty_cmd = 0;
    }
    update_capped(s);
    return 1;
}

uint8_t safety_clear(struct safety *s, uint8_t mask, uint32_t now_ms)
{
    uint8_t keep = 0;
    /* Faults whose cause is still present stay latched; the thermal one until the wire has
     * cooled to half the limit, so that clearing it does not chatter at the limit. */
    if (s->wire_rise_mk > s->rise_limit_mk / 2u) {
        keep |= BSP_FAULT_THERMAL_BUDGET_SPENT;
    }
    if (s->pot_low) {
        keep |= BSP_FAULT_POT_OPEN;
    }
    if (s->pot_high) {
        keep |= BSP_FAULT_POT_SHORTED;
    }
    uint8_t clear = (uint8_t)(mask & BSP_FAULTS_LATCHED & (uint8_t)~keep);
    s->faults &= (uint8_t)~clear;
    if (clear & BSP_FAULT_WATCHDOG_TRIPPED) {
        s->last_cmd_ms = now_ms;
    }
    return (mask & s->faults & BSP_FAULTS_LATCHED) ? BSP_FAULT_PERSISTS : BSP_OK;
}

void safety_pot_sample(struct safety *s, uint16_t counts)
{
    if (counts < s->cfg.pot_open_below) {
        s->pot_high = 0;
        if (s->pot_low < SAFETY_POT_DEBOUNCE) {
            s->pot_low++;
        }
        if (s->pot_low >= SAFETY_POT_DEBOUNCE) {
            trip(s, BSP_FAULT_POT_OPEN);
        }
    } else if (counts > s->cfg.pot_shorted_above) {
        s->pot_low = 0;
        if (s->pot_high < SAFETY_POT_DEBOUNCE) {
            s->pot_high++;
        }
        if (s->pot_high >= SAFETY_POT_DEBOUNCE) {
            trip(s, BSP_FAULT_POT_SHORTED);
        }
    } else {
        s->pot_low = 0;
        s->pot_high = 0;
    }
}

void safety_supply_sample(struct safety *s, uint16_t counts)
{
    if (counts > BSP_ADC_FULL_SCALE) {
        counts = BSP_ADC_FULL_SCALE;
    }
    uint32_t squared = ((uint32_t)counts * counts) >> 8;
    s->power_full = (squared * POWER_SCALE) >> 8;
    /* At most POWER_CEILING: one 32-bit division per supply sample (~140 Hz), not per tick. */
    if (s->power_full > POWER_CEILING_UNITS) {
        s->duty_ceiling = (uint16_t)(POWER_CEILING_UNITS * BSP_DUTY_FULL_SCALE / s->power_full);
    } else {
        s->duty_ceiling = BSP_DUTY_FULL_SCALE;
    }
    update_capped(s);
}

void safety_supply_copy(struct safety *dst, const struct safety *src)
{
    dst->power_full = src->power_full;
    dst->duty_ceiling = src->duty_ceiling;
    update_capped(dst);
}

uint16_t safety_output(const struct safety *s)
{
    if (!s->enabled || (s->faults & BSP_FAULTS_LATCHED)) {
        return 0;
    }
    uint16_t limit = duty_limit(s);
    return s->duty_cmd < limit ? s->duty_cmd : limit;
}

/* x >> (8 + k) for k = 4..6, as (x >> 16) << (8 - k) plus the top bits of x's second byte:
 * the same value, but the AVR compiler makes a 12- to 14-step loop of a plain 32-bit shift
 * and byte moves of this (the safety tick runs 1000 times a second per channel). */
#define SHR_8_PLUS(x, k) ((((x) >> 16) << (8 - (k))) | (uint32_t)((uint8_t)((x) >> 8) >> (k)))

static uint32_t wire_rise_mk(uint32_t heat_uj)
{
    uint32_t scaled = (heat_uj >> 2) * WIRE_MK_SCALE;
    return SHR_8_PLUS(scaled, 6);        /* >> 14 */
}

static uint32_t tube_rise_mk(uint32_t heat_uj)
{
    uint32_t scaled = (heat_uj >> 4) * TUBE_MK_SCALE;
    return SHR_8_PLUS(scaled, 4);        /* >> 12 */
}

static uint32_t take(uint32_t *heat_uj, uint32_t flow_uj)
{
    if (flow_uj > *heat_uj) {
        flow_uj = *heat_uj;
    }
    *heat_uj -= flow_uj;
    return flow_uj;
}

void safety_tick(struct safety *s, uint32_t now_ms)
{
    /* The millisecond that ends now, on the two nodes (device.h): the wire and the tube
     * exchange heat across the gap, the tube sheds to the air, then the wire takes the Joule
     * heat P = d V^2 / R_A of the measured supply (rounded up). */
    uint32_t rise_w = s->wire_rise_mk;   /* = wire_rise_mk(heat_wire_uj): set below and at init */
    uint32_t rise_t = tube_rise_mk(s->heat_tube_uj);
    if (rise_w >= rise_t) {
        s->heat_tube_uj += take(&s->heat_wire_uj, ((rise_w - rise_t) * WIRE_TUBE_SCALE) >> 16);
    } else {
        s->heat_wire_uj += take(&s->heat_tube_uj, ((rise_t - rise_w) * WIRE_TUBE_SCALE) >> 16);
    }
    take(&s->heat_tube_uj, (rise_t * AMBIENT_SCALE) >> 16);
    uint32_t joule = (uint32_t)safety_output(s) * s->power_full
                     + ((1UL << POWER_FRACTION_BITS) - 1u);
    s->heat_wire_uj += SHR_8_PLUS(joule, POWER_FRACTION_BITS - 8);   /* >> 13, rounded up */
    s->wire_rise_mk = wire_rise_mk(s->heat_wire_uj);
    if (s->wire_rise_mk >= s->rise_limit_mk) {
        trip(s, BSP_FAULT_THERMAL_BUDGET_SPENT);
    }
    if (s->enabled && !(s->faults & BSP_FAULTS_LATCHED)
        && (uint32_t)(now_ms - s->last_cmd_ms) > s->cfg.watchdog_timeout_ms) {
        trip(s, BSP_FAULT_WATCHDOG_TRIPPED);
    }
}

uint16_t safety_thermal_load(const struct safety *s)
{
    /* rise / (100 x limit_dk) in counts of 10000; limit_dk >= 10, rise < 2^32 / 100. */
    uint32_t load = s->wire_rise_mk * 100u / s->cfg.thermal_limit_dk;
    return load > BSP_THERMAL_FULL_SCALE ? (uint16_t)BSP_THERMAL_FULL_SCALE : (uint16_t)load;
}

uint8_t safety_thermal_load_n(const struct safety *s)
{
    /* safety_thermal_load / 40 in one division: floor(floor(100 r / L) / 40) = floor(5 r / 2 L)
     * for whole numbers, and either saturates at the same rise. */
    uint32_t load = s->wire_rise_mk * 5u / (2u * (uint32_t)s->cfg.thermal_limit_dk);
    return load > BSP_THERMAL_N_FULL_SCALE ? (uint8_t)BSP_THERMAL_N_FULL_SCALE : (uint8_t)load;
}
