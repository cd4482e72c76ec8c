/* Heater safety (see safety.h). Every rule here has a twin in FirmwareSafety (Python). */
#include "safety.h"

void safety_default_config(struct bsp_config *c)
{
    c->watchdog_timeout_ms = 100;
    c->duty_cap_counts = 5000;
    c->thermal_budget_ms = 2000;
    c->thermal_tau_ms = 6000;
    c->feedback_rate_hz = 200;
    c->pot_open_below = 16;
    c->pot_shorted_above = 4079;
}

uint8_t safety_config_valid(const struct bsp_config *c)
{
    if (c->watchdog_timeout_ms < 10 || c->watchdog_timeout_ms > 5000
        || c->duty_cap_counts > BSP_DUTY_FULL_SCALE
        || c->thermal_budget_ms < 1
        || c->thermal_tau_ms < 100
        || c->feedback_rate_hz < 10 || c->feedback_rate_hz > 200
        || c->pot_open_below > BSP_ADC_FULL_SCALE || c->pot_shorted_above > BSP_ADC_FULL_SCALE
        || c->pot_open_below >= c->pot_shorted_above) {
        return BSP_INVALID_VALUE;
    }
    return BSP_OK;
}

static void update_capped(struct safety *s)
{
    if (s->duty_cmd > s->cfg.duty_cap_counts) {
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

void safety_init(struct safety *s, uint8_t after_reset)
{
    safety_default_config(&s->cfg);
    s->enabled = 0;
    s->faults = after_reset ? BSP_FAULT_RESET_BROWN_OUT : 0;
    s->duty_cmd = 0;
    s->last_cmd_ms = 0;
    s->thermal_acc = 0;
    s->pot_low = 0;
    s->pot_high = 0;
}

uint8_t safety_configure(struct safety *s, const struct bsp_config *c)
{
    if (safety_config_valid(c) != BSP_OK) {
        return BSP_INVALID_VALUE;
    }
    s->cfg = *c;
    update_capped(s);
    return BSP_OK;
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
    /* Faults whose cause is still present stay latched; the thermal one until the integral
     * has leaked to half the budget, so that clearing it does not chatter at the limit. */
    if (s->thermal_acc > (uint32_t)s->cfg.thermal_budget_ms * (BSP_THERMAL_FULL_SCALE / 2)) {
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

uint16_t safety_output(const struct safety *s)
{
    if (!s->enabled || (s->faults & BSP_FAULTS_LATCHED)) {
        return 0;
    }
    return s->duty_cmd < s->cfg.duty_cap_counts ? s->duty_cmd : s->cfg.duty_cap_counts;
}

void safety_tick(struct safety *s, uint32_t now_ms)
{
    /* Leaky integral of the duty applied during the millisecond that ends now. */
    s->thermal_acc -= s->thermal_acc / s->cfg.thermal_tau_ms;
    s->thermal_acc += safety_output(s);
    if (s->thermal_acc >= (uint32_t)s->cfg.thermal_budget_ms * BSP_THERMAL_FULL_SCALE) {
        trip(s, BSP_FAULT_THERMAL_BUDGET_SPENT);
    }
    if (s->enabled && !(s->faults & BSP_FAULTS_LATCHED)
        && (uint32_t)(now_ms - s->last_cmd_ms) > s->cfg.watchdog_timeout_ms) {
        trip(s, BSP_FAULT_WATCHDOG_TRIPPED);
    }
}

uint16_t safety_thermal_load(const struct safety *s)
{
    uint32_t load = s->thermal_acc / s->cfg.thermal_budget_ms;
    return load > BSP_THERMAL_FULL_SCALE ? (uint16_t)BSP_THERMAL_FULL_SCALE : (uint16_t)load;
}
