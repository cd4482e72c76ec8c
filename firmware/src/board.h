/*
 * Board definitions: ATmega328P at 16 MHz (Arduino Uno / Nano). Wiring in firmware/README.md.
 */
#ifndef BOARD_H
#define BOARD_H

#ifndef F_CPU
#define F_CPU 16000000UL
#endif

#define FIRMWARE_NAME "bsv-fw"
#define FIRMWARE_VERSION 0x0400        /* major << 8 | minor */

/* Heater channels (the Makefile's CHANNELS, 1..6); bsp_protocol.h checks the range. */
#ifndef BSP_CHANNELS
#define BSP_CHANNELS 1
#endif

#if BSP_CHANNELS == 1
/* Heater MOSFET gate: OC1A = PB1 = Arduino D9. Timer1 at 8 kHz; Timer2 keeps time. */
#define HEATER_DDR DDRB
#define HEATER_PORT PORTB
#define HEATER_BIT PB1
#define PWM_FREQUENCY_HZ 8000u
#define PWM_TOP ((uint16_t)(F_CPU / PWM_FREQUENCY_HZ - 1u))   /* ICR1, 1999 */
#else
/*
 * N > 1: the six hardware PWM outputs, all three timers in fast PWM on one 7812.5 Hz carrier
 * (an 8-bit timer keeps both its outputs only at TOP 0xFF: 16 MHz / 8 / 256), Timer0's
 * overflow keeping time. Channel: pin (Arduino), compare unit:
 *   0: PB1 (D9) OC1A, 1: PB2 (D10) OC1B, 2: PD6 (D6) OC0A, 3: PD5 (D5) OC0B,
 *   4: PD3 (D3) OC2B, 5: PB3 (D11, also ISP MOSI) OC2A.
 * Resolution: Timer1 1/2048 (TOP = ICR1 = 2047), Timers 0 and 2 1/256.
 */
#define PWM_FREQUENCY_HZ 7812u          /* 7812.5 Hz, reported rounded down */
#define PWM_TOP1 2047u                  /* ICR1: 16 MHz / 2048 */
#define PWM_TOP8 255u
/* PORTB / PORTD bits of the channels' gates, driven low from reset on. */
#define HEATER_PORTB_BITS ((uint8_t)(_BV(PB1) | (BSP_CHANNELS > 1 ? _BV(PB2) : 0) \
    | (BSP_CHANNELS > 5 ? _BV(PB3) : 0)))
#define HEATER_PORTD_BITS ((uint8_t)((BSP_CHANNELS > 2 ? _BV(PD6) : 0) \
    | (BSP_CHANNELS > 3 ? _BV(PD5) : 0) | (BSP_CHANNELS > 4 ? _BV(PD3) : 0)))
#endif

/* Status LED: PB5 = Arduino D13, lit while the heater switches. */
#define LED_DDR DDRB
#define LED_PORT PORTB
#define LED_BIT PB5

/* ADC channels: potentiometer wiper on A0, supply divider on A1; reference AVCC. With N > 1
   channel i's pot is on ADC_POT_INPUTS[i]: A0, A2, A3, A4, A5, A6 (A6 only on the TQFP/QFN
   package: Nano, Pro Mini; the DIP Uno stops at 5 channels). */
#define ADC_POT_CHANNEL 0
#define ADC_SUPPLY_CHANNEL 1
#define ADC_POT_INPUTS {0, 2, 3, 4, 5, 6}
#define ADC_OVERSAMPLE 16              /* 16 x 10 bits summed, >> 2: 12-bit counts */
/* ADC clock: 125 kHz (16 MHz / 128) for one channel; 250 kHz (/ 64) for N > 1, so that N + 1
   inputs of 17 conversions each still give every pot 162 readings a second at N = 6. */
#if BSP_CHANNELS == 1
#define ADC_PRESCALER_BITS (_BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0))
#else
#define ADC_PRESCALER_BITS (_BV(ADPS2) | _BV(ADPS1))
#endif
#define VREF_MV 5000u
#define SUPPLY_DIVIDER_TOP_OHM 47000u
#define SUPPLY_DIVIDER_BOTTOM_OHM 10000u
/* Supply mV at 4095 counts: 12-bit counts = V_pin * 4096 / VREF. */
#define SUPPLY_FULL_SCALE_MV ((uint16_t)((uint32_t)VREF_MV * 4095u / 4096u \
    * (SUPPLY_DIVIDER_TOP_OHM + SUPPLY_DIVIDER_BOTTOM_OHM) / SUPPLY_DIVIDER_BOTTOM_OHM))

/* UART: 250000 8N1 with U2X: UBRR 7, exact at 16 MHz (and on the Uno's 16U2 bridge). Since
   protocol version 2 each FEEDBACK frame goes out three times, which 115200 baud cannot carry. */
#define UART_BAUD 250000UL
#define UART_UBRR ((uint16_t)((F_CPU + 4UL * UART_BAUD) / (8UL * UART_BAUD) - 1UL))
#if BSP_CHANNELS == 1
#define UART_RX_SIZE 64                /* powers of two */
#else
#define UART_RX_SIZE 128               /* N > 1: 5 ms of continuous input, for a busier CPU */
#endif
#define UART_TX_SIZE 128

#endif /* BOARD_H */
