/* nano_sim.c -- run a compiled sketch on simavr's ATmega328P at 16 MHz, its UART on a pty.
 *
 *   cc -O2 -I/usr/include/simavr firmware/sim/nano_sim.c -o nano_sim -lsimavr -lsimavrparts -lelf -lpthread -lutil
 *   ./nano_sim teop_robot.elf          (prints "pty /dev/pts/7": where its UART is)
 *   teop robot check --driver serial --device /dev/pts/7 --no-motors
 *
 * The chip runs the sketch's own machine code (the real firmware, not a model of it): what
 * the host sends arrives in its UART, what it prints comes out of the pty. Nothing is wired
 * to its pins, so the sensors read what floating inputs read. tests/test_firmware_build.py
 * talks to it through the serial driver (apt-get install simavr libsimavr-dev).
 */
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "parts/uart_pty.h"

static uart_pty_t uart;
static volatile sig_atomic_t stop = 0;

static void on_signal(int sig) { (void)sig; stop = 1; }

int main(int argc, char **argv) {
  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (argc != 2 || elf_read_firmware(argv[1], &fw) != 0) {
    fprintf(stderr, "usage: nano_sim SKETCH.elf (an ELF built for the atmega328p)\n");
    return 2;
  }
  strcpy(fw.mmcu, "atmega328p");
  fw.frequency = 16000000;
  avr_t *avr = avr_make_mcu_by_name(fw.mmcu);
  if (avr == NULL) {
    fprintf(stderr, "simavr has no atmega328p\n");
    return 2;
  }
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  uart_pty_init(avr, &uart);
  uart_pty_connect(&uart, '0');
  printf("pty %s\n", uart.pty.slavename);  /* after simavr's own messages on stdout */
  fflush(stdout);
  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  int state = cpu_Running;
  while (!stop && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
  /* No uart_pty_stop(): joining its thread can block in its select(); exit closes the pty. */
  return state == cpu_Crashed ? 1 : 0;
}
