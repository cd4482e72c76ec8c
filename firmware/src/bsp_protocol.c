/* Bowden servo protocol: framing, CRC and message layouts (see bsp_protocol.h). */
#include "bsp_protocol.h"

uint16_t bsp_crc16(const uint8_t *data, uint8_t len, uint16_t crc)
{
    /* Bitwise, no table: 512 bytes of flash saved, and 24-byte frames make speed moot. */
    while (len--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (uint8_t bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

uint8_t bsp_cobs_encode(const uint8_t *in, uint8_t len, uint8_t *out)
{
    uint8_t code_at = 0;
    uint8_t n = 1;
    uint8_t code = 1;
    uint8_t full = 0;               /* the last block closed was a full one */
    for (uint8_t i = 0; i < len; i++) {
        full = 0;
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = n++;
            code = 1;
        } else {
            out[n++] = in[i];
            code++;
            if (code == 0xFF) {     /* full block of 254: no implied zero after it */
                out[code_at] = code;
                code_at = n++;
                code = 1;
                full = 1;
            }
        }
    }
    if (full) {
        return code_at;             /* canonical: no empty block after a full one at the end */
    }
    out[code_at] = code;
    return n;
}

int16_t bsp_cobs_decode(const uint8_t *in, uint8_t len, uint8_t *out)
{
    uint8_t i = 0;
    uint8_t n = 0;
    while (i < len) {
        uint8_t code = in[i];
        if (code == 0 || (uint16_t)i + code > len) {
            return -1;
        }
        for (uint8_t k = 1; k < code; k++) {
            uint8_t b = in[i + k];
            if (b == 0) {
                return -1;
            }
            out[n++] = b;
        }
        i = (uint8_t)(i + code);
        if (code != 0xFF && i < len) {
            out[n++] = 0;
        }
    }
    return n;
}

int8_t bsp_body_size(uint8_t opcode)
{
    switch (opcode) {
    case BSP_HELLO: return BSP_HELLO_SIZE;
    case BSP_SET_DUTY: return BSP_SET_DUTY_SIZE;
    case BSP_SET_CONFIG: return BSP_SET_CONFIG_SIZE;
    case BSP_SET_ENABLE: return BSP_SET_ENABLE_SIZE;
    case BSP_CLEAR_FAULT: return BSP_CLEAR_FAULT_SIZE;
    case BSP_HELLO_ACK: return BSP_HELLO_ACK_SIZE;
    case BSP_FEEDBACK: return BSP_FEEDBACK_SIZE;
    case BSP_ACK: return BSP_ACK_SIZE;
#ifdef BSP_TEST_HOOKS
    case 0x7E: return 0;                /* TEST_HANG, simulator builds only */
#endif
    default: return -1;
    }
}

uint8_t bsp_frame_encode(uint8_t opcode, uint16_t seq, const uint8_t *body, uint8_t body_len,
                         uint8_t *out)
{
    uint8_t raw[BSP_MAX_RAW];
    if (body_len > BSP_MAX_BODY) {
        return 0;
    }
    raw[0] = opcode;
    bsp_put_u16(&raw[1], seq);
    for (uint8_t i = 0; i < body_len; i++) {
        raw[BSP_HEADER_SIZE + i] = body[i];
    }
    uint8_t n = (uint8_t)(BSP_HEADER_SIZE + body_len);
    bsp_put_u16(&raw[n], bsp_crc16(raw, n, 0xFFFFu));
    n = bsp_cobs_encode(raw, (uint8_t)(n + BSP_CRC_SIZE), out);
    out[n++] = 0;
    return n;
}

void bsp_decoder_init(struct bsp_decoder *d)
{
    uint8_t *p = (uint8_t *)d;
    for (uint16_t i = 0; i < sizeof(*d); i++) {
        p[i] = 0;
    }
}

static uint8_t decoder_error(struct bsp_decoder *d, uint16_t *counter)
{
    (*counter)++;
    d->in_error = 1;
    return 0;
}

uint8_t bsp_decoder_push(struct bsp_decoder *d, uint8_t byte, struct bsp_frame *frame)
{
    if (byte != 0) {
        if (d->len < BSP_MAX_ENCODED) {
            d->buf[d->len++] = byte;
        } else {
            d->overflow = 1;    /* keep discarding until the next delimiter */
        }
        return 0;
    }
    uint8_t len = d->len;
    uint8_t overflow = d->overflow;
    d->len = 0;
    d->overflow = 0;
    if (overflow) {
        return decoder_error(d, &d->framing_errors);
    }
    if (len == 0) {
        return 0;               /* idle delimiter */
    }
    uint8_t raw[BSP_MAX_ENCODED];
    int16_t n = bsp_cobs_decode(d->buf, len, raw);
    if (n < BSP_HEADER_SIZE + BSP_CRC_SIZE) {
        return decoder_error(d, &d->framing_errors);
    }
    uint8_t head = (uint8_t)(n - BSP_CRC_SIZE);
    if (bsp_crc16(raw, head, 0xFFFFu) != bsp_get_u16(&raw[head])) {
        return decoder_error(d, &d->crc_errors);
    }
    int8_t size = bsp_body_size(raw[0]);
    if (size < 0 || size != head - BSP_HEADER_SIZE) {
        return decoder_error(d, &d->format_errors);
    }
    frame->opcode = raw[0];
    frame->seq = bsp_get_u16(&raw[1]);
    frame->body_len = (uint8_t)size;
    for (uint8_t i = 0; i < (uint8_t)size; i++) {
        frame->body[i] = raw[BSP_HEADER_SIZE + i];
    }
    d->frames++;
    if (d->in_error) {
        d->resyncs++;
        d->in_error = 0;
    }
    return 1;
}

uint16_t bsp_get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}

void bsp_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

void bsp_put_u32(uint8_t *p, uint32_t v)
{
    bsp_put_u16(p, (uint16_t)v);
    bsp_put_u16(p + 2, (uint16_t)(v >> 16));
}

void bsp_unpack_config(const uint8_t *body, struct bsp_config *c)
{
    c->watchdog_timeout_ms = bsp_get_u16(body);
    c->duty_cap_counts = bsp_get_u16(body + 2);
    c->thermal_limit_dk = bsp_get_u16(body + 4);
    c->feedback_rate_hz = bsp_get_u16(body + 6);
    c->pot_open_below = bsp_get_u16(body + 8);
    c->pot_shorted_above = bsp_get_u16(body + 10);
}

uint8_t bsp_pack_config(const struct bsp_config *c, uint8_t *body)
{
    bsp_put_u16(body, c->watchdog_timeout_ms);
    bsp_put_u16(body + 2, c->duty_cap_counts);
    bsp_put_u16(body + 4, c->thermal_limit_dk);
    bsp_put_u16(body + 6, c->feedback_rate_hz);
    bsp_put_u16(body + 8, c->pot_open_below);
    bsp_put_u16(body + 10, c->pot_shorted_above);
    return BSP_SET_CONFIG_SIZE;
}

uint8_t bsp_pack_feedback(const struct bsp_feedback *f, uint8_t *body)
{
    bsp_put_u32(body, f->mcu_time_us);
    bsp_put_u16(body + 4, f->pot_counts);
    bsp_put_u16(body + 6, f->supply_counts);
    bsp_put_u16(body + 8, f->duty_counts);
    body[10] = f->status;
    body[11] = f->faults;
    bsp_put_u16(body + 12, f->last_duty_seq);
    bsp_put_u16(body + 14, f->thermal_load);
    body[16] = f->rx_errors;
    return BSP_FEEDBACK_SIZE;
}

uint8_t bsp_pack_hello_ack(const struct bsp_hello_ack *h, uint8_t *body)
{
    body[0] = h->protocol_version;
    bsp_put_u16(body + 1, h->firmware_version);
    for (uint8_t i = 0; i < 8; i++) {
        body[3 + i] = (uint8_t)h->firmware_name[i];
    }
    body[11] = h->reset_cause;
    bsp_put_u16(body + 12, h->pwm_frequency_hz);
    bsp_put_u16(body + 14, h->supply_full_scale_mv);
    return BSP_HELLO_ACK_SIZE;
}

uint8_t bsp_pack_ack(uint8_t opcode, uint16_t seq, uint8_t result, uint8_t *body)
{
    body[0] = opcode;
    bsp_put_u16(body + 1, seq);
    body[3] = result;
    return BSP_ACK_SIZE;
}
