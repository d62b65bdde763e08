// How fast can one process wake another on this machine, with nothing of the runtime in the way?
// (issue 10 item 4: the floor under `runtime bench-ipc`.) A publisher stamps CLOCK_MONOTONIC into
// shared memory every `gap_us` and signals; the receiver takes it blocked in read(eventfd) ("event"),
// recv on a unix datagram socket ("dgram", as iceoryx2's listener), sem_timedwait ("sem"), polling
// with nanosleep(50 us) ("poll") or spinning ("spin"). Prints p50 / p99 / max of stamp -> received, us.
// gcc -O2 -o build/wake runtime/probes/wake.c -lpthread && build/wake event 3000 3000
#define _GNU_SOURCE
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include <sys/eventfd.h>
#include <sys/mman.h>
#include <sys/wait.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <semaphore.h>

static uint64_t now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1000000000ull + t.tv_nsec; }
static int cmp(const void *a, const void *b) { uint64_t x = *(uint64_t*)a, y = *(uint64_t*)b; return x < y ? -1 : x > y; }
struct shm { sem_t sem; volatile uint64_t stamp; volatile uint64_t seq; volatile uint64_t taken; uint64_t lat[100000]; };

int main(int argc, char **argv) {
    const char *mode = argc > 1 ? argv[1] : "event";
    int n = argc > 2 ? atoi(argv[2]) : 5000, gap_us = argc > 3 ? atoi(argv[3]) : 3000;
    struct shm *s = mmap(0, sizeof *s, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_ANONYMOUS, -1, 0);
    memset(s, 0, sizeof *s);
    int efd = eventfd(0, 0);
    int sv[2]; socketpair(AF_UNIX, SOCK_DGRAM, 0, sv);
    sem_init(&s->sem, 1, 0);
    pid_t pid = fork();
    if (pid == 0) {
        prctl(PR_SET_TIMERSLACK, 1);
        uint64_t seen = 0;
        for (int i = 0; i < n; i++) {
            if (!strcmp(mode, "event")) { uint64_t v; if (read(efd, &v, 8) != 8) return 1; }
            else if (!strcmp(mode, "dgram")) { char b; if (recv(sv[1], &b, 1, 0) != 1) return 1; }
            else if (!strcmp(mode, "sem")) { struct timespec dl; clock_gettime(CLOCK_REALTIME, &dl); dl.tv_sec += 1; sem_timedwait(&s->sem, &dl); }
            else if (!strcmp(mode, "poll")) { while (s->seq == seen) { struct timespec d = {0, 50000}; nanosleep(&d, 0); } }
            else { while (s->seq == seen) __builtin_ia32_pause(); }
            uint64_t t = now();
            seen = s->seq;
            s->lat[i] = t - s->stamp;
            s->taken = seen;
        }
        return 0;
    }
    for (int i = 0; i < n; i++) {
        while (i > 0 && s->seq != s->taken) __builtin_ia32_pause();  // one stamp in flight at a time
        struct timespec d = {gap_us / 1000000, (gap_us % 1000000) * 1000}; nanosleep(&d, 0);
        s->stamp = now(); __sync_synchronize(); s->seq = i + 1;
        if (!strcmp(mode, "event")) { uint64_t one = 1; if (write(efd, &one, 8) != 8) return 1; }
        else if (!strcmp(mode, "dgram")) { char b = 0; if (send(sv[0], &b, 1, 0) != 1) return 1; }
        else if (!strcmp(mode, "sem")) sem_post(&s->sem);
    }
    waitpid(pid, 0, 0);
    qsort(s->lat, n, 8, cmp);
    printf("%s: n %d gap %d us: p50 %.1f p99 %.1f max %.1f us\n", mode, n, gap_us, s->lat[n / 2] / 1e3, s->lat[n * 99 / 100] / 1e3, s->lat[n - 1] / 1e3);
    return 0;
}
