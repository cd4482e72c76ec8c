/*
 * Board definitions: ATmega328P at 16 MHz (Arduino Uno / Nano). Wiring in firmware/README.md.
 */
#ifndef BOARD_H
#define BOARD_H

#ifndef F_CPU
#define F_CPU 16000000UL
#endif

#define FIRMWARE_NAME "bsv-fw"
#define FIRMWARE_VERSION 0x0300        /* major << 8 | minor */

/* Heater MOSFET gate: OC1A = PB1 = Arduino D9. */
#define HEATER_DDR DDRB
#define HEATER_PORT PORTB
#define HEATER_BIT PB1
#define PWM_FREQUENCY_HZ 8000u
#define PWM_TOP ((uint16_t)(F_CPU / PWM_FREQUENCY_HZ - 1u))   /* ICR1, 1999 */

/* Status LED: PB5 = Arduino D13, lit while the heater switches. */
#define LED_DDR DDRB
#define LED_PORT PORTB
#define LED_BIT PB5

/* ADC channels: potentiometer wiper on A0, supply divider on A1; reference AVCC. */
#define ADC_POT_CHANNEL 0
#define ADC_SUPPLY_CHANNEL 1
#define ADC_OVERSAMPLE 16              /* 16 x 10 bits summed, >> 2: 12-bit counts */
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
#define UART_RX_SIZE 64                /* powers of two */
#define UART_TX_SIZE 128

#endif /* BOARD_H */
