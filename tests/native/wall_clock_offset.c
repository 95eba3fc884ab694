/* An LD_PRELOAD shim that steps the wall clock of the processes it is loaded into, and only
 * that: CLOCK_REALTIME (and its coarse variant), gettimeofday() and time() read the kernel's
 * clock plus an offset in seconds read from the file named by CTR_WALL_OFFSET_FILE (re-read
 * every 50 ms of monotonic time); CLOCK_MONOTONIC, sleeps and timed waits are untouched, as
 * when NTP or `date -s` steps a real machine's clock. Used by tests/test_clock_jump.py, which
 * compiles it with gcc. (libfaketime 0.9.10 cannot do this: with an unfaked monotonic clock
 * its clock_nanosleep wrapper fails Python's time.sleep with EINVAL.) */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <fcntl.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

typedef int (*clock_gettime_fn)(clockid_t, struct timespec *);

static clock_gettime_fn real_clock_gettime;
static long long offset_ns;     /* atomically read and written */
static long long next_read_ns;  /* monotonic time of the next read of the file */

static clock_gettime_fn real(void) {
    clock_gettime_fn f = __atomic_load_n(&real_clock_gettime, __ATOMIC_ACQUIRE);
    if (!f) {
        f = (clock_gettime_fn)dlsym(RTLD_NEXT, "clock_gettime");
        __atomic_store_n(&real_clock_gettime, f, __ATOMIC_RELEASE);
    }
    return f;
}

static long long monotonic_ns(void) {
    struct timespec t;
    real()(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* the offset (ns); the file holds seconds, e.g. "+3600" or "-3600.5" */
static long long offset(void) {
    long long now = monotonic_ns();
    if (now >= __atomic_load_n(&next_read_ns, __ATOMIC_RELAXED)) {
        __atomic_store_n(&next_read_ns, now + 50000000LL, __ATOMIC_RELAXED);
        const char *path = getenv("CTR_WALL_OFFSET_FILE");
        int fd = path ? open(path, O_RDONLY | O_CLOEXEC) : -1;
        if (fd >= 0) {
            char buf[64];
            ssize_t n = read(fd, buf, sizeof buf - 1);
            close(fd);
            if (n > 0) {
                buf[n] = 0;
                char *end;
                double s = strtod(buf, &end);
                if (end != buf)
                    __atomic_store_n(&offset_ns, (long long)(s * 1e9), __ATOMIC_RELAXED);
            }
        }
    }
    return __atomic_load_n(&offset_ns, __ATOMIC_RELAXED);
}

static void shift(struct timespec *t) {
    long long ns = (long long)t->tv_sec * 1000000000LL + t->tv_nsec + offset();
    t->tv_sec = ns / 1000000000LL;
    t->tv_nsec = ns % 1000000000LL;
    if (t->tv_nsec < 0) {
        t->tv_nsec += 1000000000LL;
        t->tv_sec -= 1;
    }
}

int clock_gettime(clockid_t id, struct timespec *t) {
    int rc = real()(id, t);
    if (rc == 0 && (id == CLOCK_REALTIME || id == CLOCK_REALTIME_COARSE))
        shift(t);
    return rc;
}

int gettimeofday(struct timeval *tv, void *tz) {
    (void)tz;
    struct timespec t;
    if (clock_gettime(CLOCK_REALTIME, &t) != 0)
        return -1;
    if (tv) {
        tv->tv_sec = t.tv_sec;
        tv->tv_usec = t.tv_nsec / 1000;
    }
    return 0;
}

time_t time(time_t *out) {
    struct timespec t;
    clock_gettime(CLOCK_REALTIME, &t);
    if (out)
        *out = t.tv_sec;
    return t.tv_sec;
}
