/*
 * Bowden servo protocol (firmware/PROTOCOL.md), version 4: framing, CRC and message layouts.
 *
 * Portable C99 with no AVR headers, so the host test suite compiles this same file with gcc
 * and checks it byte for byte against the Python codec (core/link/protocol.py).
 * A frame on the wire is COBS(opcode u8 | seq u16 | body | crc16 u16) followed by 0x00;
 * integers are little-endian and the CRC is CRC-16/CCITT-FALSE over opcode, seq and body.
 * BSP_CHANNELS (1..6, the Makefile's CHANNELS) is the board's heater channel count: 1 speaks
 * the single-channel frames of version 3, 2..6 the _N frames of version 4 (SET_DUTY_N,
 * FEEDBACK_N with Reed-Solomon parity, SET_CONFIG_N, CLEAR_FAULT_N).
 */
#ifndef BSP_PROTOCOL_H
#define BSP_PROTOCOL_H

#include <stdint.h>

#ifndef BSP_CHANNELS
#define BSP_CHANNELS 1
#endif
#if BSP_CHANNELS < 1 || BSP_CHANNELS > 6
#error "BSP_CHANNELS must be 1..6"
#endif

#define BSP_PROTOCOL_VERSION 4
#define BSP_FEEDBACK_COPIES 3          /* each FEEDBACK frame goes out this many times */
#define BSP_HEADER_SIZE 3
#define BSP_CRC_SIZE 2
/* Bytes before COBS: every frame the MCU receives is smaller, and every frame it sends but
   FEEDBACK_N (BSP_FEEDBACK_N_RAW, encoded apart by bsp_frame_encode_fec). */
#define BSP_MAX_RAW 32
#define BSP_MAX_ENCODED (BSP_MAX_RAW + 1)
#define BSP_MAX_BODY (BSP_MAX_RAW - BSP_HEADER_SIZE - BSP_CRC_SIZE)
#define BSP_DUTY_FULL_SCALE 10000u     /* duty counts at 100 % on */
#define BSP_THERMAL_FULL_SCALE 10000u  /* thermal_load with the wire's rise at its limit */
#define BSP_ADC_FULL_SCALE 4095u       /* 12-bit oversampled counts */

enum bsp_opcode {
    BSP_HELLO = 0x01,
    BSP_SET_DUTY = 0x02,
    BSP_SET_CONFIG = 0x03,
    BSP_SET_ENABLE = 0x04,
    BSP_CLEAR_FAULT = 0x05,
    BSP_SET_DUTY_N = 0x06,             /* N > 1: one duty per channel, 0xFFFF = no new duty */
    BSP_SET_CONFIG_N = 0x07,           /* N > 1: u8 channel (0xFF = all) + a SET_CONFIG body */
    BSP_CLEAR_FAULT_N = 0x08,          /* N > 1: u8 channel (0xFF = all) + u8 mask */
    BSP_HELLO_ACK = 0x81,
    BSP_FEEDBACK = 0x82,
    BSP_ACK = 0x83,
    BSP_FEEDBACK_N = 0x84,             /* N > 1: every channel, one copy with RS parity */
};

/* Body sizes, bytes. */
#define BSP_HELLO_SIZE 1
#define BSP_SET_DUTY_SIZE 2
#define BSP_SET_CONFIG_SIZE 12
#define BSP_SET_ENABLE_SIZE 1
#define BSP_CLEAR_FAULT_SIZE 1
#define BSP_HELLO_ACK_SIZE 17
#define BSP_FEEDBACK_SIZE 17
#define BSP_ACK_SIZE 4
#define BSP_SET_DUTY_N_SIZE (2 * BSP_CHANNELS)
#define BSP_SET_CONFIG_N_SIZE (1 + BSP_SET_CONFIG_SIZE)
#define BSP_CLEAR_FAULT_N_SIZE 2
#define BSP_FEEDBACK_N_HEAD 10             /* time, supply, status, rx_errors, last_duty_seq */
#define BSP_FEEDBACK_N_CHANNEL 6           /* pot, duty, faults, thermal_load */
#define BSP_FEEDBACK_N_SIZE (BSP_FEEDBACK_N_HEAD + BSP_FEEDBACK_N_CHANNEL * BSP_CHANNELS)
#define BSP_DUTY_KEEP 0xFFFFu              /* SET_DUTY_N: no new duty, watchdog not fed */
#define BSP_ALL_CHANNELS 0xFFu             /* SET_CONFIG_N / CLEAR_FAULT_N: every channel */
#define BSP_THERMAL_N_FULL_SCALE 250u      /* FEEDBACK_N thermal_load with the rise at its limit */
/* FEEDBACK_N on the wire: COBS(raw) | COBS(6 RS parity bytes over COBS(raw)) | 0x00. */
#define BSP_FEC_PARITY 6
#define BSP_FEEDBACK_N_RAW (BSP_HEADER_SIZE + BSP_FEEDBACK_N_SIZE + BSP_CRC_SIZE)
#define BSP_FEEDBACK_N_WIRE (BSP_FEEDBACK_N_RAW + 1 + BSP_FEC_PARITY + 1 + 1)

/* Fault flags (Feedback.faults); bits 6 and 7 belong to the host and are never set here. */
#define BSP_FAULT_WATCHDOG_TRIPPED 0x01u
#define BSP_FAULT_DUTY_CAPPED 0x02u
#define BSP_FAULT_THERMAL_BUDGET_SPENT 0x04u
#define BSP_FAULT_POT_OPEN 0x08u
#define BSP_FAULT_POT_SHORTED 0x10u
#define BSP_FAULT_RESET_BROWN_OUT 0x20u
#define BSP_FAULTS_LATCHED 0x3Du

/* Status flags (Feedback.status). */
#define BSP_STATUS_CONNECTED 0x01u
#define BSP_STATUS_ENABLED 0x02u
#define BSP_STATUS_HEATER_ON 0x04u

/* Ack.result */
enum bsp_result {
    BSP_OK = 0,
    BSP_INVALID_VALUE = 1,
    BSP_NOT_CONNECTED = 2,
    BSP_FAULT_ACTIVE = 3,
    BSP_FAULT_PERSISTS = 4,
    BSP_ABOVE_CEILING = 5,             /* SET_CONFIG asks for more than a compiled ceiling */
};

struct bsp_frame {
    uint8_t opcode;
    uint16_t seq;
    uint8_t body_len;
    uint8_t body[BSP_MAX_BODY];
};

struct bsp_decoder {
    uint8_t buf[BSP_MAX_ENCODED];
    uint8_t len;
    uint8_t overflow;
    uint8_t in_error;
    uint16_t frames;
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t format_errors;
    uint16_t resyncs;
};

struct bsp_config {
    uint16_t watchdog_timeout_ms;
    uint16_t duty_cap_counts;
    uint16_t thermal_limit_dk;         /* limit of the wire's modelled rise above ambient, 0.1 K */
    uint16_t feedback_rate_hz;
    uint16_t pot_open_below;
    uint16_t pot_shorted_above;
};

struct bsp_feedback {
    uint32_t mcu_time_us;
    uint16_t pot_counts;
    uint16_t supply_counts;
    uint16_t duty_counts;
    uint8_t status;
    uint8_t faults;
    uint16_t last_duty_seq;
    uint16_t thermal_load;
    uint8_t rx_errors;
};

struct bsp_hello_ack {
    uint8_t protocol_version;
    uint16_t firmware_version;
    char firmware_name[8];           /* NUL-padded, not NUL-terminated */
    uint8_t reset_cause;
    uint16_t pwm_frequency_hz;
    uint16_t supply_full_scale_mv;
    uint8_t channels;                /* heater channels of this build, 1..6 */
};

/* One channel of FEEDBACK_N. */
struct bsp_channel_feedback {
    uint16_t pot_counts;
    uint16_t duty_counts;
    uint8_t faults;
    uint8_t thermal_load;            /* 0..250 of the wire's rise limit */
};

struct bsp_feedback_n {
    uint32_t mcu_time_us;
    uint16_t supply_counts;
    uint8_t status;
    uint8_t rx_errors;
    uint16_t last_duty_seq;
    struct bsp_channel_feedback ch[BSP_CHANNELS];
};

/* CRC-16/CCITT-FALSE: start with crc = 0xFFFF. */
uint16_t bsp_crc16(const uint8_t *data, uint8_t len, uint16_t crc);

/*
 * COBS without the delimiter; return the output length (decode: -1 if malformed). Lengths
 * are uint8_t: inputs up to 253 bytes (an encoded frame is at most 33).
 */
uint8_t bsp_cobs_encode(const uint8_t *in, uint8_t len, uint8_t *out);
int16_t bsp_cobs_decode(const uint8_t *in, uint8_t len, uint8_t *out);

/* Expected body size of an opcode, or -1 if the opcode is unknown (or unused: the _N frames
   in a 1-channel build; FEEDBACK_N, which the MCU sends and never receives). */
int8_t bsp_body_size(uint8_t opcode);

/*
 * Encode a whole wire frame (COBS and the trailing 0x00) into out, which must hold
 * BSP_MAX_ENCODED + 1 bytes. Return its length, or 0 if the body is too long.
 */
uint8_t bsp_frame_encode(uint8_t opcode, uint16_t seq, const uint8_t *body, uint8_t body_len,
                         uint8_t *out);

void bsp_decoder_init(struct bsp_decoder *d);

/*
 * Feed one received byte. Return 1 when it completed a valid frame (CRC checked, opcode
 * known, body of the right size), copied into *frame; 0 otherwise.
 */
uint8_t bsp_decoder_push(struct bsp_decoder *d, uint8_t byte, struct bsp_frame *frame);

/* Little-endian field access. */
uint16_t bsp_get_u16(const uint8_t *p);
void bsp_put_u16(uint8_t *p, uint16_t v);
void bsp_put_u32(uint8_t *p, uint32_t v);

/* Message bodies; pack functions return the body size. */
void bsp_unpack_config(const uint8_t *body, struct bsp_config *c);
uint8_t bsp_pack_config(const struct bsp_config *c, uint8_t *body);
uint8_t bsp_pack_feedback(const struct bsp_feedback *f, uint8_t *body);
uint8_t bsp_pack_hello_ack(const struct bsp_hello_ack *h, uint8_t *body);
uint8_t bsp_pack_ack(uint8_t opcode, uint16_t seq, uint8_t result, uint8_t *body);
uint8_t bsp_pack_feedback_n(const struct bsp_feedback_n *f, uint8_t *body);

/*
 * Reed-Solomon parity (PROTOCOL.md, FEEDBACK_N): GF(2^8) on x^8+x^4+x^3+x^2+1, generator
 * roots alpha^0..alpha^5; parity[0..5] = the remainder of data(x) x^6 / g(x), data[0] and
 * parity[0] the highest-degree coefficients, so data | parity is a codeword.
 */
void bsp_rs_parity(const uint8_t *data, uint8_t len, uint8_t *parity);

/*
 * Encode a whole FEEDBACK_N wire frame, C | COBS(parity over C) | 0x00, into out, which must
 * hold BSP_FEEDBACK_N_WIRE bytes. Return its length (BSP_FEEDBACK_N_WIRE).
 */
uint8_t bsp_frame_encode_fec(uint8_t opcode, uint16_t seq, const uint8_t *body, uint8_t body_len,
                             uint8_t *out);

#endif /* BSP_PROTOCOL_H */
