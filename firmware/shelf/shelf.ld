/* STM32F446ZE: 512 KiB flash, 128 KiB SRAM (112 + 16, contiguous). The netduino2's F205 in QEMU
 * maps at least as much at the same addresses, so one script serves both builds. */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 512K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    _sidata = LOADADDR(.data);
    .data :
    {
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH

    .bss (NOLOAD) :
    {
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM AT > RAM    /* its own segment: a loader must not zero-fill .bss at flash addresses */

    /DISCARD/ : { *(.ARM.exidx*) *(.comment) }
}
