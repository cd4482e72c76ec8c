/*
 * bsv_sim: run the firmware ELF under simavr in real time, its UART bridged to a pty.
 *
 *   bsv_sim FIRMWARE.elf [--link PATH] [--pot-mv MV] [--supply-mv MV] [--idle-pc LO:HI]
 *
 * Prints the pty's slave path as the first line of stdout (pyserial opens it like the Uno's
 * /dev/ttyACM0); --link also makes PATH a symlink to it. Reads commands on stdin, one a line:
 *   pot MV       set the potentiometer wiper voltage (A0), mV
 *   supply MV    set the supply-divider voltage (A1), mV at the pin
 *   adc N MV     set ADC input N (0..7), mV; every pot input starts at --pot-mv, A1 at
 *                --supply-mv
 *   pwm          answer "pwm duty=D frequency=F connected=C ocr=O top=T": the heater output
 *                on PB1 (OC1A) as the Timer1 registers define it (see report_pwm)
 *   pwm PIN      the same for any of the six compare-output pins, PIN one of PB1 PB2 PB3 PD3
 *                PD5 PD6, with "pin=PIN" first and "output=1" if its DDR bit makes it drive
 *   load         answer "load cycles=T idle_passes=K pass_cycles=G busy=B" for the time since the
 *                last "load": with --idle-pc (the byte addresses of the test build's
 *                bsp_test_idle, where a pass with nothing to do ends), K such passes, G the
 *                cycles of the shortest (a pass that nothing interrupted), and B = 1 - K G / T,
 *                the share of the CPU the firmware and its interrupts used
 *   quit         exit (so does EOF on stdin, SIGINT or SIGTERM)
 * The simulation is paced to the wall clock so that the firmware's timeouts mean what they
 * say to the host. Exit status 0 on quit, 1 on a setup error, 2 if the AVR crashed.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>
#include <avr_adc.h>
#include <avr_uart.h>

#define INPUT_QUEUE 4096

static volatile sig_atomic_t stop_requested;
static int master_fd = -1;
static int uart_xon = 1;
static uint8_t in_queue[INPUT_QUEUE];
static size_t in_head, in_len;

static avr_t *avr;

/* CPU load (the "load" command): cycles since the last report, idle passes, and the shortest
   gap between two entries to the idle function. */
static uint32_t idle_lo, idle_hi;
static avr_cycle_count_t load_start, last_idle_entry;
static uint64_t idle_passes, min_pass_cycles;

static void report_load(void)
{
    avr_cycle_count_t total = avr->cycle - load_start;
    double busy = total ? 1.0 - (double)idle_passes * (double)min_pass_cycles / (double)total
                        : 0.0;
    printf("load cycles=%llu idle_passes=%llu pass_cycles=%llu busy=%.4f\n",
           (unsigned long long)total, (unsigned long long)idle_passes,
           (unsigned long long)min_pass_cycles, busy);
    fflush(stdout);
    load_start = avr->cycle;
    idle_passes = 0;
}

/* ATmega328P data-space addresses of the registers the heater output depends on. */
#define REG_PORTB 0x25
#define REG_TCCR1A 0x80
#define REG_TCCR1B 0x81
#define REG_ICR1L 0x86
#define REG_OCR1AL 0x88
#define BIT_COM1A1 0x80
#define BIT_PB1 0x02

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static void quiet_logger(avr_t *a, const int level, const char *format, va_list ap)
{
    (void)a;
    if (level <= (getenv("BSV_LOG") ? atoi(getenv("BSV_LOG")) : LOG_WARNING)) {
        vfprintf(stderr, format, ap);
    }
}

static void on_uart_output(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t byte = (uint8_t)value;
    if (master_fd >= 0) {
        /* Nobody reading: the pty buffer fills and bytes drop, as on a real USB bridge. */
        ssize_t n = write(master_fd, &byte, 1);
        (void)n;
    }
}

static void on_uart_xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
}

static void on_uart_xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

/*
 * What the datasheet says OC1A (PB1) does with the present register values: simavr 1.6
 * schedules the compare events but does not drive the pin in fast PWM mode 14, so the duty is
 * read from the registers: COM1A1 set, clock on -> (OCR1A + 1) / (ICR1 + 1); otherwise the
 * PORTB1 level.
 */
static void report_pwm(void)
{
    const uint8_t *d = avr->data;
    unsigned top = d[REG_ICR1L] | (unsigned)d[REG_ICR1L + 1] << 8;
    unsigned ocr = d[REG_OCR1AL] | (unsigned)d[REG_OCR1AL + 1] << 8;
    int connected = (d[REG_TCCR1A] & BIT_COM1A1) && (d[REG_TCCR1B] & 0x07) == 1;
    double duty;
    double frequency = 16e6 / (top + 1.0);
    if (connected) {
        duty = ocr >= top ? 1.0 : (ocr + 1.0) / (top + 1.0);
    } else {
        duty = (d[REG_PORTB] & BIT_PB1) ? 1.0 : 0.0;
    }
    printf("pwm duty=%.4f frequency=%.1f connected=%d ocr=%u top=%u\n", duty, frequency,
           connected, ocr, top);
    fflush(stdout);
}

/*
 * The six compare outputs by the datasheet (ATmega328P, "8-bit Timer/Counter0 with PWM",
 * "16-bit Timer/Counter1", "8-bit Timer/Counter2"): data-space addresses of the control,
 * compare and port registers, and the bits that connect the pin. 16-bit registers have their
 * high byte at the next address.
 */
struct oc_pin {
    const char *name;
    int timer;                  /* 0, 1 or 2 */
    unsigned tccra, tccrb, ocr, icr;   /* icr only for Timer1 */
    uint8_t com1;               /* COMnx1: non-inverting PWM on this pin */
    unsigned ddr, port;
    uint8_t bit;
};

static const struct oc_pin oc_pins[] = {
    {"PD6", 0, 0x44, 0x45, 0x47, 0, 0x80, 0x2A, 0x2B, 0x40},   /* OC0A */
    {"PD5", 0, 0x44, 0x45, 0x48, 0, 0x20, 0x2A, 0x2B, 0x20},   /* OC0B */
    {"PB1", 1, 0x80, 0x81, 0x88, 0x86, 0x80, 0x24, 0x25, 0x02},   /* OC1A */
    {"PB2", 1, 0x80, 0x81, 0x8A, 0x86, 0x20, 0x24, 0x25, 0x04},   /* OC1B */
    {"PB3", 2, 0xB0, 0xB1, 0xB3, 0, 0x80, 0x24, 0x25, 0x08},   /* OC2A */
    {"PD3", 2, 0xB0, 0xB1, 0xB4, 0, 0x20, 0x2A, 0x2B, 0x08},   /* OC2B */
};

/* Prescaler of a clock-select value: Timers 0 and 1 share one table, Timer2 has its own;
   0 = stopped or an external clock. */
static unsigned prescaler(int timer, unsigned cs)
{
    static const unsigned sync[8] = {0, 1, 8, 64, 256, 1024, 0, 0};
    static const unsigned async[8] = {0, 1, 8, 32, 64, 128, 256, 1024};
    return timer == 2 ? async[cs & 7] : sync[cs & 7];
}

/*
 * Non-inverting fast PWM on one pin from its timer's registers (the firmware's modes: 8-bit
 * mode 3, TOP 0xFF; Timer1 mode 14, TOP ICR1): duty (OCR + 1) / (TOP + 1) while COMnx1 is
 * set and the clock runs, else the PORT level. Any other mode reports mode=-1.
 */
static void report_pin_pwm(const char *name)
{
    const uint8_t *d = avr->data;
    const struct oc_pin *p = NULL;
    for (size_t i = 0; i < sizeof(oc_pins) / sizeof(oc_pins[0]); i++) {
        if (!strcmp(oc_pins[i].name, name)) {
            p = &oc_pins[i];
        }
    }
    if (!p) {
        printf("pwm pin=%s unknown\n", name);
        fflush(stdout);
        return;
    }
    unsigned wgm = (d[p->tccra] & 3) | ((d[p->tccrb] >> 1) & (p->timer == 1 ? 0x0C : 0x04));
    unsigned top, ocr;
    int mode_ok;
    if (p->timer == 1) {
        top = d[p->icr] | (unsigned)d[p->icr + 1] << 8;
        ocr = d[p->ocr] | (unsigned)d[p->ocr + 1] << 8;
        mode_ok = wgm == 14;
    } else {
        top = 0xFF;
        ocr = d[p->ocr];
        mode_ok = wgm == 3;
    }
    unsigned scale = prescaler(p->timer, d[p->tccrb]);
    int connected = mode_ok && (d[p->tccra] & p->com1) && scale != 0;
    int output = (d[p->ddr] & p->bit) != 0;
    double duty;
    if (connected) {
        duty = ocr >= top ? 1.0 : (ocr + 1.0) / (top + 1.0);
    } else {
        duty = output && (d[p->port] & p->bit) ? 1.0 : 0.0;
    }
    double frequency = scale ? 16e6 / scale / (top + 1.0) : 0.0;
    printf("pwm pin=%s duty=%.4f frequency=%.1f connected=%d ocr=%u top=%u output=%d "
           "mode=%d\n", p->name, duty, frequency, connected, ocr, top, output,
           mode_ok ? (int)wgm : -1);
    fflush(stdout);
}

static void set_adc(int channel, uint32_t mv)
{
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, channel), mv);
}

static int handle_command(char *line)
{
    unsigned long value, input;
    char pin[8];
    if (sscanf(line, "adc %lu %lu", &input, &value) == 2 && input < 8) {
        set_adc(ADC_IRQ_ADC0 + (int)input, (uint32_t)value);
    } else if (sscanf(line, "pwm %7s", pin) == 1) {
        report_pin_pwm(pin);
    } else if (sscanf(line, "pot %lu", &value) == 1) {
        set_adc(ADC_IRQ_ADC0, (uint32_t)value);
    } else if (sscanf(line, "supply %lu", &value) == 1) {
        set_adc(ADC_IRQ_ADC1, (uint32_t)value);
    } else if (strncmp(line, "pwm", 3) == 0) {
        report_pwm();
    } else if (strncmp(line, "load", 4) == 0) {
        report_load();
    } else if (strncmp(line, "quit", 4) == 0) {
        return 1;
    } else if (line[0] != '\0' && line[0] != '\n') {
        fprintf(stderr, "bsv_sim: unknown command: %s", line);
    }
    return 0;
}

static double wall_seconds(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

int main(int argc, char **argv)
{
    const char *firmware = NULL;
    const char *link = NULL;
    unsigned long pot_mv = 2500;
    unsigned long supply_mv = 1754;          /* 10 V through the 47k / 10k divider */
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--link") && i + 1 < argc) {
            link = argv[++i];
        } else if (!strcmp(argv[i], "--pot-mv") && i + 1 < argc) {
            pot_mv = strtoul(argv[++i], NULL, 10);
        } else if (!strcmp(argv[i], "--supply-mv") && i + 1 < argc) {
            supply_mv = strtoul(argv[++i], NULL, 10);
        } else if (!strcmp(argv[i], "--idle-pc") && i + 1 < argc) {
            if (sscanf(argv[++i], "%i:%i", (int *)&idle_lo, (int *)&idle_hi) != 2) {
                fprintf(stderr, "bsv_sim: --idle-pc LO:HI\n");
                return 1;
            }
        } else if (argv[i][0] != '-' && !firmware) {
            firmware = argv[i];
        } else {
            fprintf(stderr, "usage: %s FIRMWARE.elf [--link PATH] [--pot-mv MV] "
                    "[--supply-mv MV] [--idle-pc LO:HI]\n", argv[0]);
            return 1;
        }
    }
    if (!firmware) {
        fprintf(stderr, "bsv_sim: no firmware given\n");
        return 1;
    }
    avr_global_logger_set(quiet_logger);

    elf_firmware_t f;
    memset(&f, 0, sizeof(f));
    if (elf_read_firmware(firmware, &f) != 0) {
        fprintf(stderr, "bsv_sim: cannot read %s\n", firmware);
        return 1;
    }
    strcpy(f.mmcu, "atmega328p");
    f.frequency = 16000000;
    avr = avr_make_mcu_by_name(f.mmcu);
    if (!avr) {
        fprintf(stderr, "bsv_sim: simavr has no atmega328p core\n");
        return 1;
    }
    avr_init(avr);
    avr_load_firmware(avr, &f);
    avr->vcc = avr->avcc = avr->aref = 5000;

    int slave_fd;
    char slave_name[256];
    if (openpty(&master_fd, &slave_fd, slave_name, NULL, NULL) != 0) {
        perror("bsv_sim: openpty");
        return 1;
    }
    struct termios tio;
    tcgetattr(slave_fd, &tio);
    cfmakeraw(&tio);                      /* no echo, no line editing before pyserial opens */
    tcsetattr(slave_fd, TCSANOW, &tio);
    fcntl(master_fd, F_SETFL, fcntl(master_fd, F_GETFL) | O_NONBLOCK);
    /* slave_fd stays open so that the master never sees EIO between two host sessions */
    if (link) {
        unlink(link);
        if (symlink(slave_name, link) != 0) {
            perror("bsv_sim: symlink");
            return 1;
        }
    }
    printf("%s\n", slave_name);
    fflush(stdout);

    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    signal(SIGPIPE, SIG_IGN);

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~AVR_UART_FLAG_STDIO;        /* bytes go to the pty, not to simavr's stdout */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_t *uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_output, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_uart_xoff, NULL);
    for (int input = 0; input < 8; input++) {   /* A0, A2..A7: the channels' pots */
        set_adc(ADC_IRQ_ADC0 + input, (uint32_t)(input == 1 ? supply_mv : pot_mv));
    }

    char line[256];
    size_t line_len = 0;
    int stdin_open = 1;
    int status = 0;
    double wall_start = wall_seconds();
    avr_cycle_count_t cycle_start = avr->cycle;
    while (!stop_requested) {
        for (int i = 0; i < 4000; i++) {
            uint32_t pc = avr->pc;
            int state = avr_run(avr);
            if (idle_hi && avr->pc == idle_lo && pc != idle_lo) {
                /* called the idle function (a return from an interrupt comes back past its
                   first instruction): one idle pass; a pass that no interrupt lengthened is
                   the shortest gap between two calls */
                avr_cycle_count_t gap = avr->cycle - last_idle_entry;
                if (last_idle_entry && (min_pass_cycles == 0 || gap < min_pass_cycles)) {
                    min_pass_cycles = gap;
                }
                last_idle_entry = avr->cycle;
                idle_passes++;
            }
            if (state == cpu_Done || state == cpu_Crashed) {
                fprintf(stderr, "bsv_sim: AVR %s at cycle %llu\n",
                        state == cpu_Done ? "stopped" : "crashed",
                        (unsigned long long)avr->cycle);
                status = 2;
                stop_requested = 1;
                break;
            }
        }
        /* Pace to the wall clock: sleep while the simulation is ahead of it. */
        double sim = (double)(avr->cycle - cycle_start) / avr->frequency;
        double ahead = sim - (wall_seconds() - wall_start);
        struct pollfd fds[2] = {{master_fd, POLLIN, 0}, {stdin_open ? 0 : -1, POLLIN, 0}};
        int wait_ms = ahead > 0.001 ? (int)(ahead * 1000.0) : 0;
        if (poll(fds, 2, wait_ms) > 0) {
            if (fds[0].revents & POLLIN) {
                while (in_len < INPUT_QUEUE) {
                    uint8_t byte;
                    if (read(master_fd, &byte, 1) != 1) {
                        break;
                    }
                    in_queue[(in_head + in_len++) % INPUT_QUEUE] = byte;
                }
            }
            if (fds[1].revents & (POLLIN | POLLHUP)) {
                ssize_t n = read(0, line + line_len, sizeof(line) - 1 - line_len);
                if (n <= 0) {
                    stdin_open = 0;
                    stop_requested = 1;
                } else {
                    line_len += (size_t)n;
                    line[line_len] = '\0';
                    char *nl;
                    while ((nl = strchr(line, '\n')) != NULL) {
                        *nl = '\0';
                        if (handle_command(line)) {
                            stop_requested = 1;
                        }
                        size_t used = (size_t)(nl - line) + 1;
                        memmove(line, nl + 1, line_len - used + 1);
                        line_len -= used;
                    }
                    if (line_len >= sizeof(line) - 1) {
                        line_len = 0;     /* an absurd line: forget it */
                    }
                }
            }
        }
        while (in_len && uart_xon) {
            avr_raise_irq(uart_in, in_queue[in_head]);
            in_head = (in_head + 1) % INPUT_QUEUE;
            in_len--;
        }
    }
    if (link) {
        unlink(link);
    }
    close(master_fd);
    close(slave_fd);
    avr_terminate(avr);
    return status;
}
