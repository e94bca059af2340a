/* The clock tree and the device clock (TIM2, free-running at 1 MHz). */
#include "board.h"

#ifndef SHELF_QEMU
static void pll_96mhz(void)
{
    /* HSE in bypass: on a Nucleo-144 the ST-LINK feeds its 8 MHz crystal clock into OSC_IN. A
     * board without it (ST-LINK cut off) falls back to the 16 MHz HSI, ~1 % off: timestamps and the
     * baud rate then drift by that much, so HSE is worth having. */
    uint32_t pllm = 4;                                  /* 8 MHz / 4 = 2 MHz PLL input */
    RCC->CR |= RCC_CR_HSEBYP | RCC_CR_HSEON;
    for (uint32_t i = 0; !(RCC->CR & RCC_CR_HSERDY); i++) {
        if (i > 500000u) {                              /* some 100 ms on the 16 MHz HSI */
            RCC->CR &= ~(RCC_CR_HSEON | RCC_CR_HSEBYP);
            pllm = 8;                                   /* 16 MHz / 8 = 2 MHz */
            break;
        }
    }
    /* VCO 2 MHz x 192 = 384 MHz; P /4 = 96 MHz SYSCLK; Q /8 = 48 MHz (USB, unused). Read-modify-write:
     * the F446 keeps PLLR in the top bits, which must stay valid. */
    uint32_t cfg = RCC->PLLCFGR & ~0x0F437FFFu;         /* M[5:0] N[14:6] P[17:16] SRC[22] Q[27:24] */
    cfg |= pllm | (192u << 6) | (1u << 16) | (8u << 24);
    if (pllm == 4)
        cfg |= RCC_PLLCFGR_SRC_HSE;
    RCC->PLLCFGR = cfg;
    RCC->CR |= RCC_CR_PLLON;
    while (!(RCC->CR & RCC_CR_PLLRDY))
        ;
    /* 3 wait states for 90-120 MHz at 2.7-3.6 V (both families), before the clock goes up. */
    FLASH_ACR = 3u | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    while ((FLASH_ACR & 7u) != 3u)
        ;
    /* AHB /1, APB1 /4 = 24 MHz (max 30 on the F2), APB2 /2 = 48 MHz: the buses first, then the switch. */
    RCC->CFGR = (RCC->CFGR & ~0xFCF0u) | (5u << 10) | (4u << 13);
    RCC->CFGR |= RCC_CFGR_SW_PLL;
    while ((RCC->CFGR & RCC_CFGR_SWS_MASK) != RCC_CFGR_SWS_PLL)
        ;
}
#endif

void clock_init(void)
{
#ifndef SHELF_QEMU
    pll_96mhz();
    RCC->APB1ENR |= RCC_APB1ENR_TIM2;
    (void)RCC->APB1ENR;                                  /* let the enable land before TIM2 is written */
#endif
    /* TIM2 is 32 bits wide: counting microseconds it wraps after 2^32 us (~71 min), exactly the
     * protocol's time_us, so the frame carries the counter as it stands. */
    TIM2->CR1 = 0;
    TIM2->PSC = TIM2_CLOCK_HZ / 1000000u - 1u;
    TIM2->ARR = 0xFFFFFFFFu;
    TIM2->EGR = TIM_EGR_UG;                              /* load PSC now and start from 0 */
    TIM2->CR1 = TIM_CR1_CEN;
}

uint32_t clock_us(void)
{
    return TIM2->CNT;
}
