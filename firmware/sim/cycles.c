/*
 * cycles: what the firmware's per-frame and per-tick work costs on the 16 MHz ATmega328P.
 *
 * Built with the firmware's own flags and sources (make cycles CHANNELS=N) and run under
 * simavr, which counts the AVR's cycles exactly. Timer1 runs free at clk/1 and each piece of
 * work is timed between two reads of TCNT1, less the cost of an empty pair of reads. Prints
 * one line per measurement on the UART, "cycles NAME N", then sleeps with interrupts off,
 * which ends the simulation.
 */
#include <stdint.h>
#include <stdio.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>

#include "../src/bsp_protocol.h"
#include "../src/safety.h"

static int put(char c, FILE *stream)
{
    (void)stream;
    loop_until_bit_is_set(UCSR0A, UDRE0);
    UDR0 = (uint8_t)c;
    return 0;
}

static FILE uart = FDEV_SETUP_STREAM(put, NULL, _FDEV_SETUP_WRITE);
static volatile uint16_t sink;

/* Timer1 counts between two reads, less the reads themselves (measured first). */
static uint16_t overhead;

#define TIME(name, work) do { \
        uint16_t t0 = TCNT1; \
        work; \
        uint16_t t1 = TCNT1; \
        printf("cycles %s %u\n", name, (uint16_t)(t1 - t0 - overhead)); \
    } while (0)

int main(void)
{
    static struct safety s;
    static struct bsp_feedback_n f;
    static uint8_t body[BSP_FEEDBACK_N_SIZE];
    static uint8_t wire[BSP_FEEDBACK_N_WIRE];
    uint8_t parity[BSP_FEC_PARITY];

    UCSR0B = _BV(TXEN0);
    stdout = &uart;
    TCCR1A = 0;
    TCCR1B = _BV(CS10);                  /* normal mode, clk / 1 */
    uint16_t t0 = TCNT1;
    uint16_t t1 = TCNT1;
    overhead = (uint16_t)(t1 - t0);

    /* A FEEDBACK_N of every channel with busy fields: no zero bytes, so COBS and the parity
       see a full-length code (the worst case: every byte takes the table path). */
    f.mcu_time_us = 0x12345678UL;
    f.supply_counts = 1437;
    f.status = 7;
    f.rx_errors = 3;
    f.last_duty_seq = 0x4242;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        f.ch[i].pot_counts = (uint16_t)(1500u + 111u * i);
        f.ch[i].duty_counts = (uint16_t)(1234u + 1001u * i);
        f.ch[i].faults = 2;
        f.ch[i].thermal_load = (uint8_t)(17 + i);
    }
    uint8_t len = bsp_pack_feedback_n(&f, body);
    uint8_t n = 0;
    printf("channels %u\n", (unsigned)BSP_CHANNELS);
    printf("raw %u wire %u\n", (unsigned)BSP_FEEDBACK_N_RAW, (unsigned)BSP_FEEDBACK_N_WIRE);
    TIME("feedback_n_encode", n = bsp_frame_encode_fec(BSP_FEEDBACK_N, 0x1111, body, len, wire));
    TIME("rs_parity", bsp_rs_parity(wire, BSP_FEEDBACK_N_RAW + 1, parity));
    TIME("crc16", sink = bsp_crc16(wire, BSP_FEEDBACK_N_RAW, 0xFFFFu));
    printf("wire_len %u\n", n);

#if BSP_CHANNELS > 1
    /* Receiving one SET_DUTY_N: every byte through the decoder (COBS, CRC at the delimiter),
       then each channel's command. */
    static struct bsp_decoder decoder;
    static struct bsp_frame frame;
    uint8_t duties[BSP_SET_DUTY_N_SIZE];
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        bsp_put_u16(duties + 2 * i, (uint16_t)(1234u + 1001u * i));
    }
    n = bsp_frame_encode(BSP_SET_DUTY_N, 0x2222, duties, sizeof(duties), wire);
    bsp_decoder_init(&decoder);
    uint8_t got = 0;
    TIME("set_duty_n_decode", for (uint8_t i = 0; i < n; i++) {
        got |= bsp_decoder_push(&decoder, wire[i], &frame);
    });
    printf("set_duty_n_bytes %u decoded %u\n", n, got);
    safety_init(&s, 0);
    TIME("set_duty_n_commands", for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        safety_command(&s, bsp_get_u16(frame.body + 2 * i), 5);
    });
#endif

    /* One channel's safety tick while it heats at 10 V (1437 counts), a hot wire and tube. */
    safety_init(&s, 0);
    safety_supply_sample(&s, 1437);
    safety_set_enabled(&s, 1, 0);
    safety_command(&s, 5000, 0);
    for (uint32_t ms = 1; ms <= 200; ms++) {
        safety_tick(&s, ms);
        safety_command(&s, 5000, ms);
    }
    TIME("safety_tick", safety_tick(&s, 201));
    TIME("safety_supply_sample", safety_supply_sample(&s, 2500));
    TIME("safety_pot_sample", safety_pot_sample(&s, 2048));
    cli();
    sleep_cpu();
    for (;;) {
    }
}
