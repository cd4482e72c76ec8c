/*
 * Bowden-tube SMA servo firmware for the ATmega328P (avr-libc, no Arduino core).
 *
 * One channel (CHANNELS=1): Timer1 drives the heater MOSFET with 8 kHz PWM on OC1A, Timer2
 * keeps a 1 ms tick and the microsecond clock. N channels (CHANNELS=2..6): all three timers
 * drive the six PWM outputs at 7812.5 Hz and Timer0's overflow keeps time (board.h).
 * The ADC oversamples the potentiometers and the supply in its interrupt, and the UART moves
 * COBS frames through two ring buffers. The main loop decodes commands, runs the safety logic
 * (safety.c, one instance per channel) every millisecond, applies its output to the PWM and
 * sends FEEDBACK (FEEDBACK_N) at the configured rate. The AVR watchdog resets a loop that
 * stops turning; at any reset the pins go high-impedance and the gate pull-downs hold the
 * heaters off.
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
#if BSP_CHANNELS == 1
    HEATER_PORT &= (uint8_t)~_BV(HEATER_BIT);   /* drive the gate low from the first cycles */
    HEATER_DDR |= _BV(HEATER_BIT);
#else
    PORTB &= (uint8_t)~HEATER_PORTB_BITS;       /* every gate low from the first cycles */
    DDRB |= HEATER_PORTB_BITS;
    PORTD &= (uint8_t)~HEATER_PORTD_BITS;
    DDRD |= HEATER_PORTD_BITS;
#endif
}

#if BSP_CHANNELS == 1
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

#else
/* ---- time: Timer0's overflow, every 2048 cycles = 128 us; 0.5 us per TCNT0 count -------- */

static volatile uint32_t ms_counter;
static volatile uint32_t us_counter;
static uint16_t ms_fraction_us;

ISR(TIMER0_OVF_vect)
{
    us_counter += 128u;
    ms_fraction_us += 128u;
    if (ms_fraction_us >= 1000u) {       /* 7.8125 overflows a millisecond, on average exact */
        ms_fraction_us -= 1000u;
        ms_counter++;
    }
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
    uint32_t u = us_counter;
    uint8_t t = TCNT0;
    if ((TIFR0 & _BV(TOV0)) && t < 200) {
        u += 128u;                       /* the counter wrapped; its interrupt is pending */
    }
    SREG = sreg;
    return u + (t >> 1);
}

/* ---- heater PWM: Timer1 mode 14 (TOP = ICR1), Timers 0 and 2 mode 3 (TOP 0xFF) --------- */

static uint16_t pwm_width[BSP_CHANNELS];  /* timer counts high per period, 0 = off */
static uint16_t pwm_duty[BSP_CHANNELS];   /* the duty they were computed from */

static void clock_and_pwm_init(void)
{
    /* The three carriers a third of a period apart, so that the heaters' current pulses do
       not all start together: Timer1 reaches BOTTOM 683 cycles after Timer0, Timer2 1365. */
    TCCR0A = _BV(WGM01) | _BV(WGM00);    /* outputs disconnected until duty > 0 */
    TCCR1A = _BV(WGM11);
    ICR1 = PWM_TOP1;
    TCNT0 = 0;
    TCNT1 = PWM_TOP1 + 1u - 683u;
    TIMSK0 = _BV(TOIE0);
#if BSP_CHANNELS > 4
    TCCR2A = _BV(WGM21) | _BV(WGM20);
    TCNT2 = 85;
    TCCR2B = _BV(CS21);                  /* clk / 8 */
#endif
    TCCR0B = _BV(CS01);                  /* clk / 8 */
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
}

/* Connect (width > 0) or disconnect a compare output; disconnected, the pin is driven low
   (fast PWM with OCR = 0 would still give a one-cycle pulse). */
#define PWM_SET(width, ocr, tccra, com, port, bit) do { \
        if (width) { \
            ocr = (width) - 1u; \
            tccra |= _BV(com); \
        } else { \
            tccra &= (uint8_t)~_BV(com); \
            port &= (uint8_t)~_BV(bit); \
        } \
    } while (0)

static void pwm_apply(uint8_t channel, uint16_t duty_counts)
{
    if (duty_counts == pwm_duty[channel]) {
        return;                          /* every pass: spare six 32-bit divisions */
    }
    pwm_duty[channel] = duty_counts;
    uint16_t top = channel < 2 ? PWM_TOP1 : PWM_TOP8;
    uint16_t width = (uint16_t)(((uint32_t)duty_counts * (top + 1u)) / BSP_DUTY_FULL_SCALE);
    if (width == pwm_width[channel]) {
        return;                          /* touch the timer only on a change */
    }
    pwm_width[channel] = width;
    switch (channel) {
    case 0: PWM_SET(width, OCR1A, TCCR1A, COM1A1, PORTB, PB1); break;
    case 1: PWM_SET(width, OCR1B, TCCR1A, COM1B1, PORTB, PB2); break;
#if BSP_CHANNELS > 2
    case 2: PWM_SET(width, OCR0A, TCCR0A, COM0A1, PORTD, PD6); break;
#endif
#if BSP_CHANNELS > 3
    case 3: PWM_SET(width, OCR0B, TCCR0A, COM0B1, PORTD, PD5); break;
#endif
#if BSP_CHANNELS > 4
    case 4: PWM_SET(width, OCR2B, TCCR2A, COM2B1, PORTD, PD3); break;
#endif
#if BSP_CHANNELS > 5
    case 5: PWM_SET(width, OCR2A, TCCR2A, COM2A1, PORTB, PB3); break;
#endif
    default: break;
    }
    uint8_t on = 0;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        on |= pwm_width[i] != 0;
    }
    if (on) {
        LED_PORT |= _BV(LED_BIT);
    } else {
        LED_PORT &= (uint8_t)~_BV(LED_BIT);
    }
}
#endif

/* ---- ADC: interrupt-driven, alternating channels, first sample after a switch dropped -- */

static void adc_start(uint8_t channel)
{
    ADMUX = _BV(REFS0) | channel;        /* AVCC reference */
    ADCSRA = _BV(ADEN) | _BV(ADSC) | _BV(ADIE) | ADC_PRESCALER_BITS;
}

#if BSP_CHANNELS == 1
static volatile uint16_t adc_pot;
static volatile uint16_t adc_supply;
static volatile uint8_t adc_pot_fresh;
static volatile uint8_t adc_supply_fresh;
static uint16_t adc_sum;
static uint8_t adc_count;
static uint8_t adc_channel;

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

#else
/* Slots 0..N-1 are the channels' pots, slot N the supply. */
static const uint8_t adc_pot_inputs[6] = ADC_POT_INPUTS;
static volatile uint16_t adc_pot[BSP_CHANNELS];
static volatile uint16_t adc_supply;
static volatile uint8_t adc_pot_fresh;   /* bit i: a new reading of channel i's pot */
static volatile uint8_t adc_supply_fresh;
static uint16_t adc_sum;
static uint8_t adc_count;
static uint8_t adc_slot;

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
    if (adc_slot < BSP_CHANNELS) {
        adc_pot[adc_slot] = adc_sum >> 2;
        adc_pot_fresh |= (uint8_t)(1u << adc_slot);
        adc_slot++;
    } else {
        adc_supply = adc_sum >> 2;
        adc_supply_fresh = 1;
        adc_slot = 0;
    }
    adc_sum = 0;
    adc_count = 0;
    adc_start(adc_slot < BSP_CHANNELS ? adc_pot_inputs[adc_slot] : ADC_SUPPLY_CHANNEL);
}
#endif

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

static struct safety safety[BSP_CHANNELS];
static struct bsp_decoder decoder;
static struct bsp_frame frame;
static uint16_t tx_seq;
static uint16_t last_duty_seq;           /* newest SET_DUTY(_N) taken, or the session's HELLO */
static uint8_t connected;
static uint8_t invalid_commands;         /* refused SET_DUTY(_N): out of range, or older */
static uint32_t feedback_period_us;
#if BSP_CHANNELS > 1
static uint16_t duplicates;              /* SET_DUTY_N copies of the one taken: not errors */
static uint32_t link_ms;                 /* last valid SET_DUTY_N (or enable, watchdog clear) */
static uint16_t link_timeout_ms;         /* the shortest channel watchdog: all off at once */
#endif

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
    h.channels = BSP_CHANNELS;
    send_frame(BSP_HELLO_ACK, body, bsp_pack_hello_ack(&h, body));
}

/* Whether 16-bit sequence number seq comes after ref (modular: less than half a turn on). */
static uint8_t seq_newer(uint16_t seq, uint16_t ref)
{
    uint16_t ahead = (uint16_t)(seq - ref);
    return ahead != 0 && ahead < 0x8000u;
}

/* Whether a SET_CONFIG_N / CLEAR_FAULT_N channel byte selects channel i. */
static uint8_t selects(uint8_t channel, uint8_t i)
{
    return channel == BSP_ALL_CHANNELS || channel == i;
}

/* SET_ENABLE, board-wide. One channel: refused while any fault is latched. N > 1: refused
   only while RESET_BROWN_OUT is latched; a channel with another latched fault stays cut. */
static uint8_t set_enabled(uint8_t enable, uint32_t now_ms)
{
#if BSP_CHANNELS == 1
    return safety_set_enabled(&safety[0], enable, now_ms);
#else
    uint8_t result = BSP_OK;
    for (uint8_t i = 0; enable && i < BSP_CHANNELS; i++) {
        if (safety[i].faults & BSP_FAULT_RESET_BROWN_OUT) {
            result = BSP_FAULT_ACTIVE;
        }
    }
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        if (enable && result == BSP_OK) {
            safety_enable_latched(&safety[i], now_ms);
        } else {
            safety_set_enabled(&safety[i], 0, now_ms);
        }
    }
    link_ms = now_ms;
    return result;
#endif
}

/* SET_CONFIG (every channel) and SET_CONFIG_N: all or nothing; feedback_rate_hz is the
   board's, the last one set wins. */
static uint8_t configure(uint8_t channel, const struct bsp_config *config)
{
    uint8_t result = safety_config_valid(config);
    if (result != BSP_OK) {
        return result;
    }
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        if (selects(channel, i)) {
            safety_configure(&safety[i], config);
        }
    }
    feedback_period_us = 1000000UL / config->feedback_rate_hz;
#if BSP_CHANNELS > 1
    link_timeout_ms = WATCHDOG_CEILING_MS;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        if (safety[i].cfg.watchdog_timeout_ms < link_timeout_ms) {
            link_timeout_ms = safety[i].cfg.watchdog_timeout_ms;
        }
    }
#endif
    return BSP_OK;
}

/* CLEAR_FAULT (every channel) and CLEAR_FAULT_N: FAULT_PERSISTS if any selected channel
   keeps a requested fault. */
static uint8_t clear_faults(uint8_t channel, uint8_t mask, uint32_t now_ms)
{
    uint8_t result = BSP_OK;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        if (selects(channel, i) && safety_clear(&safety[i], mask, now_ms) != BSP_OK) {
            result = BSP_FAULT_PERSISTS;
        }
    }
#if BSP_CHANNELS > 1
    if (mask & BSP_FAULT_WATCHDOG_TRIPPED) {
        link_ms = now_ms;                /* as a channel's watchdog restarts at its clear */
    }
#endif
    return result;
}

#if BSP_CHANNELS > 1
/* SET_DUTY_N: whole or not at all. A copy of the one taken is a duplicate (the host sends
   each in SET_DUTY_COPIES copies); an older one, or one with a duty above full scale, is refused. */
static void set_duty_n(uint32_t now_ms)
{
    if (frame.seq == last_duty_seq) {
        duplicates++;
        return;
    }
    if (!seq_newer(frame.seq, last_duty_seq)) {
        invalid_commands++;
        return;
    }
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        uint16_t duty = bsp_get_u16(frame.body + 2 * i);
        if (duty > BSP_DUTY_FULL_SCALE && duty != BSP_DUTY_KEEP) {
            invalid_commands++;
            return;
        }
    }
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        uint16_t duty = bsp_get_u16(frame.body + 2 * i);
        if (duty != BSP_DUTY_KEEP) {     /* 0xFFFF: keep the duty, leave the watchdog unfed */
            safety_command(&safety[i], duty, now_ms);
        }
    }
    last_duty_seq = frame.seq;
    link_ms = now_ms;
}

/* A channel byte past the board's channels (and not 0xFF). */
static uint8_t bad_channel(uint8_t channel)
{
    return channel >= BSP_CHANNELS && channel != BSP_ALL_CHANNELS;
}
#endif

static void handle_frame(uint32_t now_ms)
{
    struct bsp_config config;
    switch (frame.opcode) {
    case BSP_HELLO:
        /* A new session starts disabled, whatever the version; a mismatch stays unconnected. */
        connected = frame.body[0] == BSP_PROTOCOL_VERSION;
        set_enabled(0, now_ms);
        last_duty_seq = frame.seq;       /* only SET_DUTY sent after this HELLO counts */
        send_hello_ack();
        return;
    case BSP_SET_DUTY:
    case BSP_SET_CONFIG:
    case BSP_SET_ENABLE:
    case BSP_CLEAR_FAULT:
#if BSP_CHANNELS > 1
    case BSP_SET_DUTY_N:
    case BSP_SET_CONFIG_N:
    case BSP_CLEAR_FAULT_N:
#endif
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
        if (frame.opcode != BSP_SET_DUTY
#if BSP_CHANNELS > 1
            && frame.opcode != BSP_SET_DUTY_N
#endif
            ) {
            send_ack(BSP_NOT_CONNECTED);
        }
        return;
    }
    switch (frame.opcode) {
    case BSP_SET_DUTY:
#if BSP_CHANNELS == 1
        /* A replayed or reordered command is dropped: it neither heats nor feeds the
           watchdog. */
        if (seq_newer(frame.seq, last_duty_seq)
            && safety_command(&safety[0], bsp_get_u16(frame.body), now_ms)) {
            last_duty_seq = frame.seq;
        } else {
            invalid_commands++;
        }
#else
        invalid_commands++;              /* N > 1 takes SET_DUTY_N only */
#endif
        break;
    case BSP_SET_CONFIG:
        bsp_unpack_config(frame.body, &config);
        send_ack(configure(BSP_ALL_CHANNELS, &config));
        break;
    case BSP_SET_ENABLE:
        send_ack(frame.body[0] > 1 ? BSP_INVALID_VALUE : set_enabled(frame.body[0], now_ms));
        break;
    case BSP_CLEAR_FAULT:
        send_ack(clear_faults(BSP_ALL_CHANNELS, frame.body[0], now_ms));
        break;
#if BSP_CHANNELS > 1
    case BSP_SET_DUTY_N:
        set_duty_n(now_ms);
        break;
    case BSP_SET_CONFIG_N:
        bsp_unpack_config(frame.body + 1, &config);
        send_ack(bad_channel(frame.body[0]) ? BSP_INVALID_VALUE
                 : configure(frame.body[0], &config));
        break;
    case BSP_CLEAR_FAULT_N:
        send_ack(bad_channel(frame.body[0]) ? BSP_INVALID_VALUE
                 : clear_faults(frame.body[0], frame.body[1], now_ms));
        break;
#endif
    default:
        break;
    }
}

static uint8_t rx_error_count(uint8_t overruns)
{
    return (uint8_t)(decoder.crc_errors + decoder.framing_errors + decoder.format_errors
                     + invalid_commands + overruns);
}

#if BSP_CHANNELS == 1
static void send_feedback(uint32_t now_us, const uint16_t *duty)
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
    f.duty_counts = duty[0];
    f.status = (uint8_t)((connected ? BSP_STATUS_CONNECTED : 0)
                         | (safety[0].enabled ? BSP_STATUS_ENABLED : 0)
                         | (duty[0] ? BSP_STATUS_HEATER_ON : 0));
    f.faults = safety[0].faults;
    f.last_duty_seq = last_duty_seq;
    f.thermal_load = safety_thermal_load(&safety[0]);
    f.rx_errors = rx_error_count(overruns);
    send_frame_copies(BSP_FEEDBACK, body, bsp_pack_feedback(&f, body), BSP_FEEDBACK_COPIES);
}
#else
static void send_feedback(uint32_t now_us, const uint16_t *duty)
{
    struct bsp_feedback_n f;
    uint8_t body[BSP_FEEDBACK_N_SIZE];
    uint8_t wire[BSP_FEEDBACK_N_WIRE];
    uint8_t heating = 0;
    uint8_t sreg = SREG;
    cli();
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        f.ch[i].pot_counts = adc_pot[i];
    }
    f.supply_counts = adc_supply;
    uint8_t overruns = rx_overruns;
    SREG = sreg;
    f.mcu_time_us = now_us;
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        f.ch[i].duty_counts = duty[i];
        f.ch[i].faults = safety[i].faults;
        f.ch[i].thermal_load = safety_thermal_load_n(&safety[i]);
        heating |= duty[i] != 0;
    }
    f.status = (uint8_t)((connected ? BSP_STATUS_CONNECTED : 0)
                         | (safety[0].enabled ? BSP_STATUS_ENABLED : 0)
                         | (heating ? BSP_STATUS_HEATER_ON : 0));
    f.last_duty_seq = last_duty_seq;
    f.rx_errors = rx_error_count(overruns);
    /* One copy with Reed-Solomon parity (PROTOCOL.md, FEEDBACK_N). */
    uint8_t n = bsp_frame_encode_fec(BSP_FEEDBACK_N, tx_seq, body, bsp_pack_feedback_n(&f, body),
                                     wire);
    if (uart_send(wire, n)) {
        tx_seq++;
    }
}
#endif

#ifdef BSP_TEST_HOOKS
/* Test builds: a main-loop pass that found nothing to do ends in here, so that the simulator
   can tell idle cycles from busy ones by the program counter (bsv_sim --idle-pc, "load"). */
void bsp_test_idle(void) __attribute__((noinline, used, externally_visible));
void bsp_test_idle(void)
{
    for (uint8_t i = 0; i < 16; i++) {
        __asm__ volatile ("nop");
    }
}
#endif
/* Something happened in this pass (a byte, a sample, a tick, a feedback): only then can the
   outputs change, and only a pass without it is idle. */
#define PASS_BUSY() (pass_busy = 1)

int main(void)
{
    /* A reset of any kind is reported: power-on, external, brown-out or watchdog. */
    for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
        safety_init(&safety[i], 1);
    }
    bsp_decoder_init(&decoder);
    feedback_period_us = 1000000UL / safety[0].cfg.feedback_rate_hz;
    LED_DDR |= _BV(LED_BIT);
#if BSP_CHANNELS == 1
    pwm_init();
    clock_init();
#else
    link_timeout_ms = safety[0].cfg.watchdog_timeout_ms;
    clock_and_pwm_init();
#endif
    uart_init();
    adc_start(ADC_POT_CHANNEL);
    wdt_enable(WDTO_60MS);
    sei();

    uint16_t duty[BSP_CHANNELS] = {0};
    uint32_t tick_ms = millis();
    uint32_t next_feedback_us = micros() + feedback_period_us;
    for (;;) {
        uint8_t pass_busy = 0;
        wdt_reset();
        int16_t byte;
        while ((byte = uart_getc()) >= 0) {
            PASS_BUSY();
            if (bsp_decoder_push(&decoder, (uint8_t)byte, &frame)) {
                handle_frame(tick_ms);
            }
        }
#if BSP_CHANNELS == 1
        if (adc_pot_fresh) {
            cli();
            uint16_t pot = adc_pot;
            adc_pot_fresh = 0;
            sei();
            PASS_BUSY();
            safety_pot_sample(&safety[0], pot);
        }
#else
        if (adc_pot_fresh) {
            for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
                cli();
                uint8_t fresh = adc_pot_fresh & (uint8_t)(1u << i);
                uint16_t pot = adc_pot[i];
                adc_pot_fresh &= (uint8_t)~(1u << i);
                sei();
                if (fresh) {
                    PASS_BUSY();
                    safety_pot_sample(&safety[i], pot);
                }
            }
        }
#endif
        if (adc_supply_fresh) {
            cli();
            uint16_t supply = adc_supply;
            adc_supply_fresh = 0;
            sei();
            PASS_BUSY();
            safety_supply_sample(&safety[0], supply);
            for (uint8_t i = 1; i < BSP_CHANNELS; i++) {
                safety_supply_copy(&safety[i], &safety[0]);   /* same supply: no division */
            }
        }
        uint32_t now_ms = millis();
        while (tick_ms != now_ms) {
            PASS_BUSY();
            ++tick_ms;
            for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
                safety_tick(&safety[i], tick_ms);
            }
#if BSP_CHANNELS > 1
            /* The board's link watchdog: no valid SET_DUTY_N at all cuts every channel. */
            if (safety[0].enabled && (uint32_t)(tick_ms - link_ms) > link_timeout_ms) {
                for (uint8_t i = 0; i < BSP_CHANNELS; i++) {
                    safety_link_lost(&safety[i]);
                }
            }
#endif
        }
#if BSP_CHANNELS == 1
        (void)pass_busy;                 /* one channel: as before, every pass */
        duty[0] = safety_output(&safety[0]);
        pwm_apply(duty[0]);
#else
        for (uint8_t i = 0; pass_busy && i < BSP_CHANNELS; i++) {
            duty[i] = safety_output(&safety[i]);
            pwm_apply(i, duty[i]);
        }
#endif
        uint32_t now_us = micros();
        if ((int32_t)(now_us - next_feedback_us) >= 0) {
            next_feedback_us += feedback_period_us;
            if ((int32_t)(now_us - next_feedback_us) >= 0) {
                next_feedback_us = now_us + feedback_period_us;   /* fell behind: no burst */
            }
            PASS_BUSY();
            send_feedback(now_us, duty);
        }
#ifdef BSP_TEST_HOOKS
        if (!pass_busy) {
            bsp_test_idle();
        }
#endif
    }
}
