/* STM32F405 as QEMU's netduinoplus2 models it: 1 MiB flash (aliased at 0), 128 KiB SRAM. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 1024K
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}
