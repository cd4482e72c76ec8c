/* Bowden servo protocol: framing, CRC and message layouts (see bsp_protocol.h). */
#include "bsp_protocol.h"

#ifdef __AVR__
#include <util/crc16.h>
#endif

uint16_t bsp_crc16(const uint8_t *data, uint8_t len, uint16_t crc)
{
#ifdef __AVR__
    /* avr-libc's XMODEM update is this polynomial, unreflected (only its start value, 0,
       differs, and the caller gives 0xFFFF): 4 times faster than the loop below. */
    while (len--) {
        crc = _crc_xmodem_update(crc, *data++);
    }
#else
    /* Bitwise, no table: 512 bytes of flash saved. */
    while (len--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (uint8_t bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
#endif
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
#if BSP_CHANNELS > 1
    case BSP_SET_DUTY_N: return BSP_SET_DUTY_N_SIZE;
    case BSP_SET_CONFIG_N: return BSP_SET_CONFIG_N_SIZE;
    case BSP_CLEAR_FAULT_N: return BSP_CLEAR_FAULT_N_SIZE;
#endif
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
    body[16] = h->channels;
    return BSP_HELLO_ACK_SIZE;
}

uint8_t bsp_pack_ack(uint8_t opcode, uint16_t seq, uint8_t result, uint8_t *body)
{
    body[0] = opcode;
    bsp_put_u16(body + 1, seq);
    body[3] = result;
    return BSP_ACK_SIZE;
}

/* ---- Reed-Solomon parity for FEEDBACK_N ----------------------------------------------------
 * GF(2^8) on x^8+x^4+x^3+x^2+1 (0x11D), alpha = 2. RS_EXP[i] = alpha^i for i < 510 (twice
 * round, so that a sum of two logs needs no reduction mod 255), RS_LOG[alpha^i] = i (RS_LOG[0]
 * unused). On the AVR both live in flash: 766 bytes there instead of RAM. */
#ifdef __AVR__
#include <avr/pgmspace.h>
#define RS_TABLE(name, size) static const uint8_t name[size] PROGMEM
#define RS_READ(table, i) pgm_read_byte(&(table)[i])
#else
#define RS_TABLE(name, size) static const uint8_t name[size]
#define RS_READ(table, i) ((table)[i])
#endif

RS_TABLE(RS_EXP, 510) = {
    0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80, 0x1d, 0x3a, 0x74, 0xe8, 0xcd, 0x87, 0x13, 0x26,
    0x4c, 0x98, 0x2d, 0x5a, 0xb4, 0x75, 0xea, 0xc9, 0x8f, 0x03, 0x06, 0x0c, 0x18, 0x30, 0x60, 0xc0,
    0x9d, 0x27, 0x4e, 0x9c, 0x25, 0x4a, 0x94, 0x35, 0x6a, 0xd4, 0xb5, 0x77, 0xee, 0xc1, 0x9f, 0x23,
    0x46, 0x8c, 0x05, 0x0a, 0x14, 0x28, 0x50, 0xa0, 0x5d, 0xba, 0x69, 0xd2, 0xb9, 0x6f, 0xde, 0xa1,
    0x5f, 0xbe, 0x61, 0xc2, 0x99, 0x2f, 0x5e, 0xbc, 0x65, 0xca, 0x89, 0x0f, 0x1e, 0x3c, 0x78, 0xf0,
    0xfd, 0xe7, 0xd3, 0xbb, 0x6b, 0xd6, 0xb1, 0x7f, 0xfe, 0xe1, 0xdf, 0xa3, 0x5b, 0xb6, 0x71, 0xe2,
    0xd9, 0xaf, 0x43, 0x86, 0x11, 0x22, 0x44, 0x88, 0x0d, 0x1a, 0x34, 0x68, 0xd0, 0xbd, 0x67, 0xce,
    0x81, 0x1f, 0x3e, 0x7c, 0xf8, 0xed, 0xc7, 0x93, 0x3b, 0x76, 0xec, 0xc5, 0x97, 0x33, 0x66, 0xcc,
    0x85, 0x17, 0x2e, 0x5c, 0xb8, 0x6d, 0xda, 0xa9, 0x4f, 0x9e, 0x21, 0x42, 0x84, 0x15, 0x2a, 0x54,
    0xa8, 0x4d, 0x9a, 0x29, 0x52, 0xa4, 0x55, 0xaa, 0x49, 0x92, 0x39, 0x72, 0xe4, 0xd5, 0xb7, 0x73,
    0xe6, 0xd1, 0xbf, 0x63, 0xc6, 0x91, 0x3f, 0x7e, 0xfc, 0xe5, 0xd7, 0xb3, 0x7b, 0xf6, 0xf1, 0xff,
    0xe3, 0xdb, 0xab, 0x4b, 0x96, 0x31, 0x62, 0xc4, 0x95, 0x37, 0x6e, 0xdc, 0xa5, 0x57, 0xae, 0x41,
    0x82, 0x19, 0x32, 0x64, 0xc8, 0x8d, 0x07, 0x0e, 0x1c, 0x38, 0x70, 0xe0, 0xdd, 0xa7, 0x53, 0xa6,
    0x51, 0xa2, 0x59, 0xb2, 0x79, 0xf2, 0xf9, 0xef, 0xc3, 0x9b, 0x2b, 0x56, 0xac, 0x45, 0x8a, 0x09,
    0x12, 0x24, 0x48, 0x90, 0x3d, 0x7a, 0xf4, 0xf5, 0xf7, 0xf3, 0xfb, 0xeb, 0xcb, 0x8b, 0x0b, 0x16,
    0x2c, 0x58, 0xb0, 0x7d, 0xfa, 0xe9, 0xcf, 0x83, 0x1b, 0x36, 0x6c, 0xd8, 0xad, 0x47, 0x8e, 0x01,
    0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80, 0x1d, 0x3a, 0x74, 0xe8, 0xcd, 0x87, 0x13, 0x26, 0x4c,
    0x98, 0x2d, 0x5a, 0xb4, 0x75, 0xea, 0xc9, 0x8f, 0x03, 0x06, 0x0c, 0x18, 0x30, 0x60, 0xc0, 0x9d,
    0x27, 0x4e, 0x9c, 0x25, 0x4a, 0x94, 0x35, 0x6a, 0xd4, 0xb5, 0x77, 0xee, 0xc1, 0x9f, 0x23, 0x46,
    0x8c, 0x05, 0x0a, 0x14, 0x28, 0x50, 0xa0, 0x5d, 0xba, 0x69, 0xd2, 0xb9, 0x6f, 0xde, 0xa1, 0x5f,
    0xbe, 0x61, 0xc2, 0x99, 0x2f, 0x5e, 0xbc, 0x65, 0xca, 0x89, 0x0f, 0x1e, 0x3c, 0x78, 0xf0, 0xfd,
    0xe7, 0xd3, 0xbb, 0x6b, 0xd6, 0xb1, 0x7f, 0xfe, 0xe1, 0xdf, 0xa3, 0x5b, 0xb6, 0x71, 0xe2, 0xd9,
    0xaf, 0x43, 0x86, 0x11, 0x22, 0x44, 0x88, 0x0d, 0x1a, 0x34, 0x68, 0xd0, 0xbd, 0x67, 0xce, 0x81,
    0x1f, 0x3e, 0x7c, 0xf8, 0xed, 0xc7, 0x93, 0x3b, 0x76, 0xec, 0xc5, 0x97, 0x33, 0x66, 0xcc, 0x85,
    0x17, 0x2e, 0x5c, 0xb8, 0x6d, 0xda, 0xa9, 0x4f, 0x9e, 0x21, 0x42, 0x84, 0x15, 0x2a, 0x54, 0xa8,
    0x4d, 0x9a, 0x29, 0x52, 0xa4, 0x55, 0xaa, 0x49, 0x92, 0x39, 0x72, 0xe4, 0xd5, 0xb7, 0x73, 0xe6,
    0xd1, 0xbf, 0x63, 0xc6, 0x91, 0x3f, 0x7e, 0xfc, 0xe5, 0xd7, 0xb3, 0x7b, 0xf6, 0xf1, 0xff, 0xe3,
    0xdb, 0xab, 0x4b, 0x96, 0x31, 0x62, 0xc4, 0x95, 0x37, 0x6e, 0xdc, 0xa5, 0x57, 0xae, 0x41, 0x82,
    0x19, 0x32, 0x64, 0xc8, 0x8d, 0x07, 0x0e, 0x1c, 0x38, 0x70, 0xe0, 0xdd, 0xa7, 0x53, 0xa6, 0x51,
    0xa2, 0x59, 0xb2, 0x79, 0xf2, 0xf9, 0xef, 0xc3, 0x9b, 0x2b, 0x56, 0xac, 0x45, 0x8a, 0x09, 0x12,
    0x24, 0x48, 0x90, 0x3d, 0x7a, 0xf4, 0xf5, 0xf7, 0xf3, 0xfb, 0xeb, 0xcb, 0x8b, 0x0b, 0x16, 0x2c,
    0x58, 0xb0, 0x7d, 0xfa, 0xe9, 0xcf, 0x83, 0x1b, 0x36, 0x6c, 0xd8, 0xad, 0x47, 0x8e,
};

RS_TABLE(RS_LOG, 256) = {
    0x00, 0x00, 0x01, 0x19, 0x02, 0x32, 0x1a, 0xc6, 0x03, 0xdf, 0x33, 0xee, 0x1b, 0x68, 0xc7, 0x4b,
    0x04, 0x64, 0xe0, 0x0e, 0x34, 0x8d, 0xef, 0x81, 0x1c, 0xc1, 0x69, 0xf8, 0xc8, 0x08, 0x4c, 0x71,
    0x05, 0x8a, 0x65, 0x2f, 0xe1, 0x24, 0x0f, 0x21, 0x35, 0x93, 0x8e, 0xda, 0xf0, 0x12, 0x82, 0x45,
    0x1d, 0xb5, 0xc2, 0x7d, 0x6a, 0x27, 0xf9, 0xb9, 0xc9, 0x9a, 0x09, 0x78, 0x4d, 0xe4, 0x72, 0xa6,
    0x06, 0xbf, 0x8b, 0x62, 0x66, 0xdd, 0x30, 0xfd, 0xe2, 0x98, 0x25, 0xb3, 0x10, 0x91, 0x22, 0x88,
    0x36, 0xd0, 0x94, 0xce, 0x8f, 0x96, 0xdb, 0xbd, 0xf1, 0xd2, 0x13, 0x5c, 0x83, 0x38, 0x46, 0x40,
    0x1e, 0x42, 0xb6, 0xa3, 0xc3, 0x48, 0x7e, 0x6e, 0x6b, 0x3a, 0x28, 0x54, 0xfa, 0x85, 0xba, 0x3d,
    0xca, 0x5e, 0x9b, 0x9f, 0x0a, 0x15, 0x79, 0x2b, 0x4e, 0xd4, 0xe5, 0xac, 0x73, 0xf3, 0xa7, 0x57,
    0x07, 0x70, 0xc0, 0xf7, 0x8c, 0x80, 0x63, 0x0d, 0x67, 0x4a, 0xde, 0xed, 0x31, 0xc5, 0xfe, 0x18,
    0xe3, 0xa5, 0x99, 0x77, 0x26, 0xb8, 0xb4, 0x7c, 0x11, 0x44, 0x92, 0xd9, 0x23, 0x20, 0x89, 0x2e,
    0x37, 0x3f, 0xd1, 0x5b, 0x95, 0xbc, 0xcf, 0xcd, 0x90, 0x87, 0x97, 0xb2, 0xdc, 0xfc, 0xbe, 0x61,
    0xf2, 0x56, 0xd3, 0xab, 0x14, 0x2a, 0x5d, 0x9e, 0x84, 0x3c, 0x39, 0x53, 0x47, 0x6d, 0x41, 0xa2,
    0x1f, 0x2d, 0x43, 0xd8, 0xb7, 0x7b, 0xa4, 0x76, 0xc4, 0x17, 0x49, 0xec, 0x7f, 0x0c, 0x6f, 0xf6,
    0x6c, 0xa1, 0x3b, 0x52, 0x29, 0x9d, 0x55, 0xaa, 0xfb, 0x60, 0x86, 0xb1, 0xbb, 0xcc, 0x3e, 0x5a,
    0xcb, 0x59, 0x5f, 0xb0, 0x9c, 0xa9, 0xa0, 0x51, 0x0b, 0xf5, 0x16, 0xeb, 0x7a, 0x75, 0x2c, 0xd7,
    0x4f, 0xae, 0xd5, 0xe9, 0xe6, 0xe7, 0xad, 0xe8, 0x74, 0xd6, 0xf4, 0xea, 0xa8, 0x50, 0x58, 0xaf,
};

/* g(x) = (x - 1)(x - alpha)...(x - alpha^5) = x^6 + g1 x^5 + ... + g6 with g1..g6 = 63, 1,
 * 218, 32, 227, 38 (alpha^166, alpha^0, alpha^134, alpha^5, alpha^176, alpha^15). */
#define RS_G1_LOG 166
#define RS_G2_LOG 0
#define RS_G3_LOG 134
#define RS_G4_LOG 5
#define RS_G5_LOG 176
#define RS_G6_LOG 15

void bsp_rs_parity(const uint8_t *data, uint8_t len, uint8_t *parity)
{
    /* The division's shift register, unrolled: p0 is the remainder's highest coefficient.
       One log lookup per byte, then alpha^(log feedback + log g_j) for each coefficient. */
    uint8_t p0 = 0, p1 = 0, p2 = 0, p3 = 0, p4 = 0, p5 = 0;
    while (len--) {
        uint8_t feedback = (uint8_t)(*data++ ^ p0);
        if (feedback) {
            const uint8_t *e = RS_EXP + RS_READ(RS_LOG, feedback);
            p0 = (uint8_t)(p1 ^ RS_READ(e, RS_G1_LOG));
            p1 = (uint8_t)(p2 ^ RS_READ(e, RS_G2_LOG));
            p2 = (uint8_t)(p3 ^ RS_READ(e, RS_G3_LOG));
            p3 = (uint8_t)(p4 ^ RS_READ(e, RS_G4_LOG));
            p4 = (uint8_t)(p5 ^ RS_READ(e, RS_G5_LOG));
            p5 = RS_READ(e, RS_G6_LOG);
        } else {
            p0 = p1;
            p1 = p2;
            p2 = p3;
            p3 = p4;
            p4 = p5;
            p5 = 0;
        }
    }
    parity[0] = p0;
    parity[1] = p1;
    parity[2] = p2;
    parity[3] = p3;
    parity[4] = p4;
    parity[5] = p5;
}

uint8_t bsp_frame_encode_fec(uint8_t opcode, uint16_t seq, const uint8_t *body, uint8_t body_len,
                             uint8_t *out)
{
    uint8_t raw[BSP_FEEDBACK_N_RAW];
    uint8_t parity[BSP_FEC_PARITY];
    if (body_len > BSP_FEEDBACK_N_SIZE) {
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
    /* Parity over the COBS bytes, so that a corrupted code byte is one symbol error. */
    bsp_rs_parity(out, n, parity);
    n = (uint8_t)(n + bsp_cobs_encode(parity, BSP_FEC_PARITY, out + n));
    out[n++] = 0;
    return n;
}

uint8_t bsp_pack_feedback_n(const struct bsp_feedback_n *f, uint8_t *body)
{
    bsp_put_u32(body, f->mcu_time_us);
    bsp_put_u16(body + 4, f->supply_counts);
    body[6] = f->status;
    body[7] = f->rx_errors;
    bsp_put_u16(body + 8, f->last_duty_seq);
    uint8_t *p = body + BSP_FEEDBACK_N_HEAD;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        bsp_put_u16(p, f->ch[i].pot_counts);
        bsp_put_u16(p + 2, f->ch[i].duty_counts);
        p[4] = f->ch[i].faults;
        p[5] = f->ch[i].thermal_load;
        p += BSP_FEEDBACK_N_CHANNEL;
    }
    return BSP_FEEDBACK_N_SIZE;
}
