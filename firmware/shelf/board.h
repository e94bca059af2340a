/* What ties the firmware to one board: clocks, the potentiometer pins, the link's USART.
 *
 * Target: NUCLEO-F446ZE (STM32F446ZE, 144 pins). SHELF_QEMU builds the same code for QEMU's
 * netduino2 machine (STM32F205), whose models lack the clock tree, GPIO and DMA: see README.md.
 */
#ifndef SHELF_BOARD_H
#define SHELF_BOARD_H

#include <stdint.h>
#include "stm32.h"

/* Channels sampled, in the order of the shelf config (twin/shelves/<id>.json): 20 for "default",
 * 3 for "planar". The host gets exactly this many values per frame. */
#ifndef SHELF_CHANNELS
#define SHELF_CHANNELS 20
#endif

#define SHELF_BAUD 921600u

#ifdef SHELF_QEMU
/* QEMU's STM32F2 timers count a 1 GHz clock whatever RCC says (stm32f205_soc.c). */
#define TIM2_CLOCK_HZ 1000000000u
#define USART3_CLOCK_HZ 24000000u      /* unused by the model; keeps the BRR arithmetic the same */
#else
/* HSE 8 MHz (the ST-LINK's MCO) -> PLL 96 MHz: AHB 96, APB1 24 (timers x2 = 48), APB2 48. */
#define SYSCLK_HZ 96000000u
#define TIM2_CLOCK_HZ 48000000u
#define USART3_CLOCK_HZ 24000000u      /* 921600 baud: BRR 26, +0.16 % */
#endif

/* One potentiometer input: which A/D, which of its channels, which pin. */
struct pot_pin {
    adc_t *adc;
    uint8_t channel;
    uint8_t port, pin;
};

/* ADC1 takes the first 15 (PB0 is skipped: LD1, the green LED, hangs on it), ADC3 the other 5 on
 * port F, which only the 144-pin package has. Both scan at once, so 20 channels take no longer
 * than 15. */
#define BOARD_POT_PINS \
    {ADC1, 0, PORT_A, 0}, {ADC1, 1, PORT_A, 1}, {ADC1, 2, PORT_A, 2}, {ADC1, 3, PORT_A, 3}, \
    {ADC1, 4, PORT_A, 4}, {ADC1, 5, PORT_A, 5}, {ADC1, 6, PORT_A, 6}, {ADC1, 7, PORT_A, 7}, \
    {ADC1, 9, PORT_B, 1}, {ADC1, 10, PORT_C, 0}, {ADC1, 11, PORT_C, 1}, {ADC1, 12, PORT_C, 2}, \
    {ADC1, 13, PORT_C, 3}, {ADC1, 14, PORT_C, 4}, {ADC1, 15, PORT_C, 5}, \
    {ADC3, 9, PORT_F, 3}, {ADC3, 14, PORT_F, 4}, {ADC3, 15, PORT_F, 5}, {ADC3, 4, PORT_F, 6}, \
    {ADC3, 5, PORT_F, 7}

void clock_init(void);
uint32_t clock_us(void);               /* TIM2: the device clock, 0 at power-up, wraps at 2^32 us */

void adc_init(void);
void adc_start(void);                  /* one scan of every channel */
int adc_busy(void);
void adc_read(uint16_t *counts);       /* the finished scan, in channel order */

void uart_init(void);
int uart_getc(uint8_t *byte);          /* 1 if a received byte was waiting */
int uart_write(const uint8_t *data, uint32_t len);  /* all of it queued, or nothing (0) */
void uart_pump(void);                  /* move queued bytes to the transmitter while it has room */

#endif
