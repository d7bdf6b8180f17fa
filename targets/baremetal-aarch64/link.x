/* Memory map of the firmware on QEMU `virt` (RAM at 0x4000_0000, -m 256M).
 *
 *   0x4000_0000  QEMU puts the device tree here (unused): 512 KiB left free
 *   0x4008_0000  .text      _start (.text.boot), code, exception vectors
 *                .rodata    weight blob, cubes, poses (include_bytes!), constants
 *                .data
 *                .bss       the arena (AlignedBuffer<ARENA_BYTES>), zeroed by _start
 *                .stack     STACK_SIZE bytes, painted at boot; sp starts at __stack_top
 *   0x5000_0000  end of RAM
 *
 * Everything is loaded by QEMU (`-kernel` takes the ELF); on a board with
 * flash, put .text/.rodata in flash and .data/.bss/.stack in RAM (AT> for
 * .data and a copy loop in _start).
 */
ENTRY(_start)

MEMORY
{
    RAM (rwx) : ORIGIN = 0x40080000, LENGTH = 0x10000000 - 0x80000
}

STACK_SIZE = 0x80000; /* 512 KiB (peak 83 KiB at load); the run reports how much it used */

SECTIONS
{
    .text : ALIGN(4096)
    {
        KEEP(*(.text.boot))
        *(.text .text.*)
        . = ALIGN(2048);
        KEEP(*(.text.vectors))
    } > RAM

    .rodata : ALIGN(64)
    {
        *(.rodata .rodata.*)
    } > RAM

    .data : ALIGN(64)
    {
        *(.data .data.*)
    } > RAM

    .bss (NOLOAD) : ALIGN(64)
    {
        __bss_start = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(16);
        __bss_end = .;
    } > RAM

    .stack (NOLOAD) : ALIGN(16)
    {
        __stack_bottom = .;
        . += STACK_SIZE;
        . = ALIGN(16);
        __stack_top = .;
    } > RAM

    /DISCARD/ :
    {
        *(.eh_frame .eh_frame_hdr)
    }
}
