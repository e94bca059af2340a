/* Reset and vectors for a Cortex-M3/M4: copy .data, clear .bss, run main. No C library. */
#include <stddef.h>
#include <stdint.h>
#include "stm32.h"

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
int main(void);
void usart3_irq(void);

void reset_handler(void)
{
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata)
        *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss; dst++)
        *dst = 0;
    main();
    for (;;)
        ;
}

/* A fault or a stray interrupt stops here, where a debugger finds it; the host meanwhile sees the
 * frames stop and reports the outage. */
void halt_handler(void)
{
    for (;;)
        ;
}

/* 16 core vectors + interrupts up to USART3's (IRQ 39); no other interrupt is ever enabled. */
__attribute__((section(".vectors"), used))
void (*const vectors[16 + USART3_IRQ + 1])(void) = {
    [0] = (void (*)(void))&_estack,
    [1] = reset_handler,
    [2 ... 16 + USART3_IRQ - 1] = halt_handler,
    [16 + USART3_IRQ] = usart3_irq,
};

/* GCC may emit calls to these even in freestanding code (struct copies, zeroing loops). */
void *memcpy(void *d, const void *s, size_t n)
{
    uint8_t *dp = d;
    const uint8_t *sp = s;
    while (n--)
        *dp++ = *sp++;
    return d;
}

void *memset(void *d, int c, size_t n)
{
    uint8_t *dp = d;
    while (n--)
        *dp++ = (uint8_t)c;
    return d;
}
