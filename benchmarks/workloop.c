/* workloop: cyclictest's wake-up with rtctl's loop rule and a tick of fixed work, in C.
 *
 * The anchor bench_loop.py sets beside rtctl and cyclictest: what any loop that does rtctl's
 * work on this host would miss. Like rtctl's loop (rtctl/runtime/loop.py): sleep until
 * spin_us before each absolute deadline (clock_nanosleep, CLOCK_MONOTONIC), spin to it, then
 * the tick; a deadline a whole period past when the loop comes to it is skipped and counted
 * missed; a tick that ends after the next deadline is an overrun (the next tick runs at
 * once). The tick is a fixed amount of arithmetic calibrated to take work_us on a warm
 * core, so that a vCPU stop during it makes it longer, as it makes rtctl's tick longer.
 * SCHED_FIFO at the priority given, mlockall, and with PM_QOS 1 /dev/cpu_dma_latency held at
 * 0 (as rtctl does with a priority, and cyclictest by default).
 *
 * usage: workloop INTERVAL_US WORK_US SPIN_US PRIORITY SECONDS PM_QOS   -> one JSON line on stdout
 * build: cc -O2 -o workloop workloop.c   (bench_loop.py builds it in its work folder)
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#define HIST_US 20000

static int64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static volatile uint64_t sink;

static void work(uint64_t n) {         /* a dependent chain: no vectorising, no skipping */
    uint64_t x = sink;
    for (uint64_t i = 0; i < n; i++)
        x = x * 6364136223846793005ULL + 1442695040888963407ULL;
    sink = x;
}

static uint32_t hist[HIST_US + 1];
static uint32_t wake_hist[HIST_US + 1];

static double p50(const uint32_t *h, uint64_t count) {
    uint64_t acc = 0;
    for (int i = 0; i <= HIST_US; i++) {
        acc += h[i];
        if (2 * acc >= count)
            return i + 0.5;
    }
    return HIST_US;
}

int main(int argc, char **argv) {
    if (argc != 7) {
        fprintf(stderr, "usage: %s INTERVAL_US WORK_US SPIN_US PRIORITY SECONDS PM_QOS\n", argv[0]);
        return 2;
    }
    const int64_t period = (int64_t)(atof(argv[1]) * 1000.0), spin = (int64_t)(atof(argv[3]) * 1000.0);
    const double work_us = atof(argv[2]);
    const int prio = atoi(argv[4]);
    const int64_t total = (int64_t)(atof(argv[5]) * 1e9 / (double)period);
    if (period <= 0 || work_us < 0 || spin < 0 || total <= 0) {
        fprintf(stderr, "workloop: bad arguments\n");
        return 2;
    }
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0, fifo = 0;
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
    }
    int qos = atoi(argv[6]) ? open("/dev/cpu_dma_latency", O_WRONLY) : -1;
    if (qos >= 0) {
        int32_t zero = 0;
        if (write(qos, &zero, sizeof zero) != sizeof zero) {
            close(qos);
            qos = -1;
        }
    }
    /* Calibrate: the fastest of 20 runs of 200k steps (a warm core, no stop). */
    double ns_per_step = 1e9;
    for (int i = 0; i < 20; i++) {
        int64_t a = now_ns();
        work(200000);
        double d = (double)(now_ns() - a) / 200000.0;
        if (d < ns_per_step)
            ns_per_step = d;
    }
    const uint64_t steps = ns_per_step > 0 ? (uint64_t)(work_us * 1000.0 / ns_per_step) : 0;

    int64_t t0 = now_ns() + period, k = 0, ticks = 0, missed = 0, overruns = 0;
    int behind = 0;
    while (k < total) {
        const int64_t deadline = t0 + k * period;
        if (deadline - spin - now_ns() > 0) {
            struct timespec ts = {.tv_sec = (deadline - spin) / 1000000000LL,
                                  .tv_nsec = (deadline - spin) % 1000000000LL};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        }
        int64_t wake = now_ns();
        while (wake < deadline)
            wake = now_ns();
        int64_t late = (wake - t0) / period - k;            /* deadlines a whole period past */
        if (late > total - k)
            late = total - k;                               /* none counted past the run's end */
        if (late >= 1) {
            missed += late;
            k += late;
            if (!behind)
                overruns++;
            if (k >= total)
                break;
        }
        int64_t lat = (wake - deadline) / 1000;             /* against the deadline waited for */
        wake_hist[lat < HIST_US ? lat : HIST_US]++;
        work(steps);
        const int64_t done = now_ns();
        int64_t us = (done - wake) / 1000;
        hist[us < HIST_US ? us : HIST_US]++;
        ticks++;
        behind = done > t0 + (k + 1) * period;
        if (behind)
            overruns++;
        k++;
    }
    printf("{\"ticks\": %lld, \"missed_ticks\": %lld, \"overruns\": %lld, \"work_us_asked\": %.1f, "
           "\"compute_p50_us\": %.1f, \"wake_p50_us\": %.1f, \"ns_per_step\": %.3f, \"sched_fifo\": %s, "
           "\"memory_locked\": %s, \"pm_qos\": %s}\n",
           (long long)ticks, (long long)missed, (long long)overruns, work_us, p50(hist, (uint64_t)ticks),
           p50(wake_hist, (uint64_t)ticks), ns_per_step, fifo ? "true" : "false", locked ? "true" : "false",
           qos >= 0 ? "true" : "false");
    if (qos >= 0)
        close(qos);
    return 0;
}
