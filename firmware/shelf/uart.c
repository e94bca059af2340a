/* The link: USART3 on PD8 (TX) / PD9 (RX), which a Nucleo-144 wires to the ST-LINK's virtual COM
 * port, at 921600 baud 8N1.
 *
 * Receiving is by interrupt into a ring, so a command is never lost while the main loop encodes a
 * frame (one byte arrives every 11 us). Sending is from the main loop, which has nothing else to do:
 * it keeps the transmitter fed from a second ring and so needs no TX interrupt (nor one that QEMU's
 * model would have to get right). 1 kHz x 53 bytes is 58 % of the line; the TX ring holds 20 ms.
 */
#include "board.h"

#define RX_SIZE 64u      /* powers of two: the indices wrap by masking */
#define TX_SIZE 2048u

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint32_t rx_head, rx_tail;   /* head: written by the ISR only; tail: by the loop only */
static uint8_t tx_buf[TX_SIZE];
static uint32_t tx_head, tx_tail;            /* both in the main loop */

void uart_init(void)
{
#ifndef SHELF_QEMU
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIO(PORT_D);
    RCC->APB1ENR |= RCC_APB1ENR_USART3;
    (void)RCC->APB1ENR;
    gpio_t *d = GPIO(PORT_D);
    d->MODER = (d->MODER & ~(0xFu << 16)) | (GPIO_MODE_AF << 16) | (GPIO_MODE_AF << 18);
    d->AFR[1] = (d->AFR[1] & ~0xFFu) | 0x77u;         /* AF7 = USART3 on PD8, PD9 */
    d->PUPDR = (d->PUPDR & ~(3u << 18)) | (1u << 18);  /* RX pulled up: an unplugged line reads idle */
#endif
    /* 16x oversampling: BRR = f / baud, rounded (24 MHz / 921600 = 26.04 -> 923077 baud, +0.16 %). */
    USART3->BRR = (USART3_CLOCK_HZ + SHELF_BAUD / 2u) / SHELF_BAUD;
    USART3->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_ISER[USART3_IRQ / 32] = 1u << (USART3_IRQ % 32);
}

void usart3_irq(void)
{
    uint32_t sr = USART3->SR;
    /* Reading DR after SR clears RXNE and an overrun (ORE) alike; a byte lost to an overrun shows up
     * as a frame the receiver rejects, which the host resends after 1 s of silence. */
    if (sr & (USART_SR_RXNE | USART_SR_ORE)) {
        uint8_t b = (uint8_t)USART3->DR;
        if (rx_head - rx_tail < RX_SIZE) {
            rx_buf[rx_head % RX_SIZE] = b;
            rx_head++;
        }
    }
}

int uart_getc(uint8_t *byte)
{
    if (rx_tail == rx_head)
        return 0;
    *byte = rx_buf[rx_tail % RX_SIZE];
    rx_tail++;
    return 1;
}

int uart_write(const uint8_t *data, uint32_t len)
{
    /* A frame goes out whole or not at all: half a frame would only cost the host a resync. */
    if (TX_SIZE - (tx_head - tx_tail) < len)
        return 0;
    for (uint32_t i = 0; i < len; i++)
        tx_buf[(tx_head + i) % TX_SIZE] = data[i];
    tx_head += len;
    return 1;
}

void uart_pump(void)
{
    while (tx_tail != tx_head && (USART3->SR & USART_SR_TXE)) {
        USART3->DR = tx_buf[tx_tail % TX_SIZE];
        tx_tail++;
    }
}
