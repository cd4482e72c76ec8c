/*
 * Bowden-tube SMA servo firmware for the ATmega328P (avr-libc, no Arduino core).
 *
 * Timer1 drives the heater MOSFET with 8 kHz PWM on OC1A, Timer2 keeps a 1 ms tick and the
 * microsecond clock, the ADC oversamples the potentiometer and the supply in its interrupt,
 * and the UART moves COBS frames through two ring buffers. The main loop decodes commands,
 * runs the safety logic (safety.c) every millisecond, applies its output to the PWM and sends
 * FEEDBACK at the configured rate. The AVR watchdog resets a loop that stops turning; at any
 * reset the pins go high-impedance and the gate pull-down holds the heater off.
 */
#include <stdint.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "board.h"
#include "bsp_protocol.h"
#include "safety.h"

#define BSP_TEST_HANG 0x7E             /* test builds only: spin until the watchdog bites */

/* MCUSR as found at reset; read and cleared before main (the WDT stays on after WDRF). */
uint8_t reset_cause __attribute__((section(".noinit")));

void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
    HEATER_PORT &= (uint8_t)~_BV(HEATER_BIT);   /* drive the gate low from the first cycles */
    HEATER_DDR |= _BV(HEATER_BIT);
}

/* ---- time: Timer2 CTC at 1 kHz, 4 us per count ---------------------------------------- */

static volatile uint32_t ms_counter;

ISR(TIMER2_COMPA_vect)
{
    ms_counter++;
}

static void clock_init(void)
{
    TCCR2A = _BV(WGM21);                 /* CTC on OCR2A */
    TCCR2B = _BV(CS22);                  /* clk / 64 */
    OCR2A = 249;                         /* 250 counts of 4 us */
    TIMSK2 = _BV(OCIE2A);
}

static uint32_t millis(void)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t m = ms_counter;
    SREG = sreg;
    return m;
}

static uint32_t micros(void)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t m = ms_counter;
    uint8_t t = TCNT2;
    if ((TIFR2 & _BV(OCF2A)) && t < 200) {
        m++;                             /* the counter wrapped; its interrupt is pending */
    }
    SREG = sreg;
    return m * 1000u + (uint32_t)t * 4u;
}

/* ---- heater PWM: Timer1 fast PWM, TOP = ICR1 ------------------------------------------ */

static uint16_t pwm_width;                /* timer counts high per period, 0 = off */

static void pwm_init(void)
{
    TCCR1A = _BV(WGM11);                 /* mode 14; OC1A disconnected until duty > 0 */
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    ICR1 = PWM_TOP;
    OCR1A = 0;
    pwm_width = 0;
}

static void pwm_apply(uint16_t duty_counts)
{
    uint16_t width = (uint16_t)(((uint32_t)duty_counts * (PWM_TOP + 1u)) / BSP_DUTY_FULL_SCALE);
    if (width == pwm_width) {
        return;                          /* touch the timer only on a change */
    }
    pwm_width = width;
    if (width == 0) {
        /* Fast PWM with OCR1A = 0 still gives a one-cycle pulse: disconnect the pin instead. */
        TCCR1A = _BV(WGM11);
        HEATER_PORT &= (uint8_t)~_BV(HEATER_BIT);
        LED_PORT &= (uint8_t)~_BV(LED_BIT);
    } else {
        OCR1A = width - 1u;              /* double-buffered: takes effect at BOTTOM */
        TCCR1A = _BV(COM1A1) | _BV(WGM11);
        LED_PORT |= _BV(LED_BIT);
    }
}

/* ---- ADC: interrupt-driven, alternating channels, first sample after a switch dropped -- */

static volatile uint16_t adc_pot;
static volatile uint16_t adc_supply;
static volatile uint8_t adc_pot_fresh;
static volatile uint8_t adc_supply_fresh;
static uint16_t adc_sum;
static uint8_t adc_count;
static uint8_t adc_channel;

static void adc_start(uint8_t channel)
{
    ADMUX = _BV(REFS0) | channel;        /* AVCC reference */
    ADCSRA = _BV(ADEN) | _BV(ADSC) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
}

ISR(ADC_vect)
{
    uint16_t value = ADCW;
    if (adc_count++ != 0) {              /* sample 0 is the settling one after the switch */
        adc_sum += value;
    }
    if (adc_count <= ADC_OVERSAMPLE) {
        ADCSRA |= _BV(ADSC);
        return;
    }
    if (adc_channel == ADC_POT_CHANNEL) {
        adc_pot = adc_sum >> 2;
        adc_pot_fresh = 1;
        adc_channel = ADC_SUPPLY_CHANNEL;
    } else {
        adc_supply = adc_sum >> 2;
        adc_supply_fresh = 1;
        adc_channel = ADC_POT_CHANNEL;
    }
    adc_sum = 0;
    adc_count = 0;
    adc_start(adc_channel);
}

/* ---- UART: 250000 8N1, ring buffers ---------------------------------------------------- */

static volatile uint8_t rx_buf[UART_RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_overruns;
static volatile uint8_t tx_buf[UART_TX_SIZE];
static volatile uint8_t tx_head, tx_tail;

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A;
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (UART_RX_SIZE - 1));
    if ((status & (_BV(FE0) | _BV(DOR0))) || next == rx_tail) {
        rx_overruns++;
        byte = 0;                        /* break the frame: the decoder resyncs at 0x00 */
        if (next == rx_tail) {
            return;
        }
    }
    rx_buf[rx_head] = byte;
    rx_head = next;
}

ISR(USART_UDRE_vect)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1) & (UART_TX_SIZE - 1));
}

static void uart_init(void)
{
    UCSR0A = _BV(U2X0);                  /* before UBRR0: simavr derives the rate then */
    UBRR0 = UART_UBRR;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

static uint8_t uart_tx_free(void)
{
    return (uint8_t)((tx_tail - tx_head - 1) & (UART_TX_SIZE - 1));
}

/* Queue a whole frame or nothing, so that a full buffer never sends half a frame. */
static uint8_t uart_send(const uint8_t *data, uint8_t len)
{
    uint8_t sreg = SREG;
    cli();
    if (uart_tx_free() < len) {
        SREG = sreg;
        return 0;
    }
    for (uint8_t i = 0; i < len; i++) {
        tx_buf[tx_head] = data[i];
        tx_head = (uint8_t)((tx_head + 1) & (UART_TX_SIZE - 1));
    }
    UCSR0B |= _BV(UDRIE0);
    SREG = sreg;
    return 1;
}

static int16_t uart_getc(void)
{
    if (rx_head == rx_tail) {
        return -1;
    }
    uint8_t byte = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (UART_RX_SIZE - 1));
    return byte;
}

/* ---- application ----------------------------------------------------------------------- */

static struct safety safety;
static struct bsp_decoder decoder;
static struct bsp_frame frame;
static uint16_t tx_seq;
static uint16_t last_duty_seq;           /* newest SET_DUTY taken, or the session's HELLO */
static uint8_t connected;
static uint8_t invalid_commands;         /* refused SET_DUTY: out of range, or not newer */
static uint32_t feedback_period_us;

/* Queue a frame ``copies`` times under one sequence number; the host keeps the first copy
   that arrives whole. */
static void send_frame_copies(uint8_t opcode, const uint8_t *body, uint8_t len, uint8_t copies)
{
    uint8_t wire[BSP_MAX_ENCODED + 1];
    uint8_t n = bsp_frame_encode(opcode, tx_seq, body, len, wire);
    uint8_t sent = 0;
    for (uint8_t i = 0; n && i < copies; i++) {
        sent += uart_send(wire, n);
    }
    if (sent) {
        tx_seq++;
    }
}

static void send_frame(uint8_t opcode, const uint8_t *body, uint8_t len)
{
    send_frame_copies(opcode, body, len, 1);
}

static void send_ack(uint8_t result)
{
    uint8_t body[BSP_ACK_SIZE];
    send_frame(BSP_ACK, body, bsp_pack_ack(frame.opcode, frame.seq, result, body));
}

static void send_hello_ack(void)
{
    struct bsp_hello_ack h;
    const char *name = FIRMWARE_NAME;
    uint8_t body[BSP_HELLO_ACK_SIZE];
    h.protocol_version = BSP_PROTOCOL_VERSION;
    h.firmware_version = FIRMWARE_VERSION;
    for (uint8_t i = 0; i < 8; i++) {
        h.firmware_name[i] = *name ? *name++ : 0;
    }
    h.reset_cause = reset_cause;
    h.pwm_frequency_hz = PWM_FREQUENCY_HZ;
    h.supply_full_scale_mv = SUPPLY_FULL_SCALE_MV;
    send_frame(BSP_HELLO_ACK, body, bsp_pack_hello_ack(&h, body));
}

/* Whether 16-bit sequence number seq comes after ref (modular: less than half a turn on). */
static uint8_t seq_newer(uint16_t seq, uint16_t ref)
{
    uint16_t ahead = (uint16_t)(seq - ref);
    return ahead != 0 && ahead < 0x8000u;
}

static void handle_frame(uint32_t now_ms)
{
    struct bsp_config config;
    switch (frame.opcode) {
    case BSP_HELLO:
        /* A new session starts disabled, whatever the version; a mismatch stays unconnected. */
        connected = frame.body[0] == BSP_PROTOCOL_VERSION;
        safety_set_enabled(&safety, 0, now_ms);
        last_duty_seq = frame.seq;       /* only SET_DUTY sent after this HELLO counts */
        send_hello_ack();
        return;
    case BSP_SET_DUTY:
    case BSP_SET_CONFIG:
    case BSP_SET_ENABLE:
    case BSP_CLEAR_FAULT:
        break;
#ifdef BSP_TEST_HOOKS
    case BSP_TEST_HANG:
        for (;;) {
        }
#endif
    default:
        invalid_commands++;              /* an MCU -> host opcode: an echo or a loop-back */
        return;
    }
    if (!connected) {
        if (frame.opcode != BSP_SET_DUTY) {
            send_ack(BSP_NOT_CONNECTED);
        }
        return;
    }
    switch (frame.opcode) {
    case BSP_SET_DUTY:
        /* A replayed or reordered command is dropped: it neither heats nor feeds the
           watchdog. */
        if (seq_newer(frame.seq, last_duty_seq)
            && safety_command(&safety, bsp_get_u16(frame.body), now_ms)) {
            last_duty_seq = frame.seq;
        } else {
            invalid_commands++;
        }
        break;
    case BSP_SET_CONFIG: {
        bsp_unpack_config(frame.body, &config);
        uint8_t result = safety_configure(&safety, &config);
        if (result == BSP_OK) {
            feedback_period_us = 1000000UL / config.feedback_rate_hz;
        }
        send_ack(result);
        break;
    }
    case BSP_SET_ENABLE:
        send_ack(frame.body[0] > 1 ? BSP_INVALID_VALUE
                 : safety_set_enabled(&safety, frame.body[0], now_ms));
        break;
    case BSP_CLEAR_FAULT:
        send_ack(safety_clear(&safety, frame.body[0], now_ms));
        break;
    default:
        break;
    }
}

static void send_feedback(uint32_t now_us, uint16_t duty)
{
    struct bsp_feedback f;
    uint8_t body[BSP_FEEDBACK_SIZE];
    uint8_t sreg = SREG;
    cli();
    f.pot_counts = adc_pot;
    f.supply_counts = adc_supply;
    uint8_t overruns = rx_overruns;
    SREG = sreg;
    f.mcu_time_us = now_us;
    f.duty_counts = duty;
    f.status = (uint8_t)((connected ? BSP_STATUS_CONNECTED : 0)
                         | (safety.enabled ? BSP_STATUS_ENABLED : 0)
                         | (duty ? BSP_STATUS_HEATER_ON : 0));
    f.faults = safety.faults;
    f.last_duty_seq = last_duty_seq;
    f.thermal_load = safety_thermal_load(&safety);
    f.rx_errors = (uint8_t)(decoder.crc_errors + decoder.framing_errors + decoder.format_errors
                            + invalid_commands + overruns);
    send_frame_copies(BSP_FEEDBACK, body, bsp_pack_feedback(&f, body), BSP_FEEDBACK_COPIES);
}

int main(void)
{
    /* A reset of any kind is reported: power-on, external, brown-out or watchdog. */
    safety_init(&safety, 1);
    bsp_decoder_init(&decoder);
    feedback_period_us = 1000000UL / safety.cfg.feedback_rate_hz;
    LED_DDR |= _BV(LED_BIT);
    pwm_init();
    clock_init();
    uart_init();
    adc_start(ADC_POT_CHANNEL);
    wdt_enable(WDTO_60MS);
    sei();

    uint32_t tick_ms = millis();
    uint32_t next_feedback_us = micros() + feedback_period_us;
    for (;;) {
        wdt_reset();
        int16_t byte;
        while ((byte = uart_getc()) >= 0) {
            if (bsp_decoder_push(&decoder, (uint8_t)byte, &frame)) {
                handle_frame(tick_ms);
            }
        }
        if (adc_pot_fresh) {
            cli();
            uint16_t pot = adc_pot;
            adc_pot_fresh = 0;
            sei();
            safety_pot_sample(&safety, pot);
        }
        if (adc_supply_fresh) {
            cli();
            uint16_t supply = adc_supply;
            adc_supply_fresh = 0;
            sei();
            safety_supply_sample(&safety, supply);
        }
        uint32_t now_ms = millis();
        while (tick_ms != now_ms) {
            safety_tick(&safety, ++tick_ms);
        }
        uint16_t duty = safety_output(&safety);
        pwm_apply(duty);
        uint32_t now_us = micros();
        if ((int32_t)(now_us - next_feedback_us) >= 0) {
            next_feedback_us += feedback_period_us;
            if ((int32_t)(now_us - next_feedback_us) >= 0) {
                next_feedback_us = now_us + feedback_period_us;   /* fell behind: no burst */
            }
            send_feedback(now_us, duty);
        }
    }
}
