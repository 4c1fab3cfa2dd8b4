/* openload: an open-loop HTTP/1.1 load client for benchmarks/service_overload.py.
 *
 *   openload HOST PORT PATH BODY_FILE RATE SECONDS MAX_CONNECTIONS TIMEOUT_MS
 *
 * Requests are scheduled at RATE per second for SECONDS, whatever the answers do, and each
 * is sent on an idle keep-alive connection of a pool that grows to MAX_CONNECTIONS (a new
 * one opens when all are busy; one request in flight per connection, no pipelining). Each
 * latency counts from the request's scheduled time, so a server that falls behind cannot
 * hide it (coordinated omission). A request still unsent, or unanswered, TIMEOUT_MS after
 * its scheduled time is given up and counted as timed out, as a client with that deadline
 * would. A connection the server closes or resets with a request on it is a socket error;
 * one it closes after an answer (Connection: close) is reopened when needed.
 *
 * Prints one JSON object: scheduled, sent, answered per status, timed_out, socket_errors,
 * connections opened, 503s with Retry-After, and per status the p50 / p99 latency in ms.
 * The asyncio client this replaces could not offer twice the capacity of the fast server
 * stack from the same 2-core machine.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/epoll.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

enum { CONNECTING, IDLE, BUSY, CLOSED };
#define INBUF 65536
#define MAXSTATUS 600

typedef struct {
    int fd, state, close_after;
    double sched;        /* scheduled time of the request in flight */
    size_t out_off;      /* bytes of the request written so far */
    char in[INBUF];
    size_t in_len;
} conn_t;

typedef struct { double *v; size_t n, cap; } vec_t;

static char *req;
static size_t req_len;
static struct sockaddr_in addr;
static int ep;
static conn_t *conns;
static int nconns, max_conns, opened;
static long answered[MAXSTATUS], timed_out, socket_errors, sent, retry_after;
static vec_t lat[MAXSTATUS];
static double timeout_s;

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void push(vec_t *v, double x) {
    if (v->n == v->cap) {
        v->cap = v->cap ? 2 * v->cap : 1024;
        v->v = realloc(v->v, v->cap * sizeof(double));
    }
    v->v[v->n++] = x;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double quantile(vec_t *v, double q) {
    size_t i = (size_t)(q * (v->n - 1) + 0.5);
    return v->v[i];
}

static void drop(conn_t *c) {
    epoll_ctl(ep, EPOLL_CTL_DEL, c->fd, NULL);
    close(c->fd);
    c->state = CLOSED;
    c->fd = -1;
}

static conn_t *open_conn(void) {
    conn_t *c = NULL;
    for (int i = 0; i < nconns; i++)
        if (conns[i].state == CLOSED) { c = &conns[i]; break; }
    if (!c) {
        if (nconns == max_conns) return NULL;
        c = &conns[nconns++];
    }
    int fd = socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK, 0);
    int one = 1;
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    if (connect(fd, (struct sockaddr *)&addr, sizeof addr) < 0 && errno != EINPROGRESS) {
        close(fd);
        socket_errors++;
        c->state = CLOSED;
        return NULL;
    }
    c->fd = fd;
    c->state = CONNECTING;
    c->close_after = 0;
    c->out_off = 0;
    c->in_len = 0;
    struct epoll_event ev = {.events = EPOLLIN | EPOLLOUT, .data.ptr = c};
    epoll_ctl(ep, EPOLL_CTL_ADD, fd, &ev);
    opened++;
    return c;
}

static void flush(conn_t *c) {
    while (c->out_off < req_len) {
        ssize_t n = write(c->fd, req + c->out_off, req_len - c->out_off);
        if (n < 0) {
            if (errno == EAGAIN) return;
            socket_errors++;
            drop(c);
            return;
        }
        c->out_off += n;
    }
}

static void start(conn_t *c, double sched) {
    c->state = BUSY;
    c->sched = sched;
    c->out_off = 0;
    sent++;
    flush(c);
}

/* One complete response at the head of c->in, or 0 (needs more bytes). */
static int take_response(conn_t *c) {
    char *end = memmem(c->in, c->in_len, "\r\n\r\n", 4);
    if (!end) return 0;
    size_t head = end + 4 - c->in, body = 0;
    int status = atoi(c->in + 9), has_retry = 0, closing = 0;
    for (char *p = c->in; p < end; p++) {
        if (*p != '\n') continue;
        if (!strncasecmp(p + 1, "content-length:", 15)) body = strtoul(p + 16, NULL, 10);
        if (!strncasecmp(p + 1, "retry-after:", 12)) has_retry = 1;
        if (!strncasecmp(p + 1, "connection: close", 17)) closing = 1;
    }
    if (c->in_len < head + body) return 0;
    double l = now() - c->sched;
    if (status < 0 || status >= MAXSTATUS) status = 0;
    if (l > timeout_s) {
        timed_out++;
    } else {
        answered[status]++;
        push(&lat[status], l * 1e3);
        if (status == 503 && has_retry) retry_after++;
    }
    memmove(c->in, c->in + head + body, c->in_len - head - body);
    c->in_len -= head + body;
    c->state = IDLE;
    c->close_after = closing;
    return 1;
}

static void on_event(conn_t *c, unsigned events) {
    if (c->state == CONNECTING) {
        int err = 0;
        socklen_t len = sizeof err;
        getsockopt(c->fd, SOL_SOCKET, SO_ERROR, &err, &len);
        if (err) { socket_errors++; drop(c); return; }
        c->state = IDLE;
        struct epoll_event ev = {.events = EPOLLIN, .data.ptr = c};
        epoll_ctl(ep, EPOLL_CTL_MOD, c->fd, &ev);
        return;
    }
    if ((events & EPOLLOUT) && c->state == BUSY) flush(c);
    if (c->state == CLOSED || !(events & (EPOLLIN | EPOLLHUP | EPOLLERR))) return;
    for (;;) {
        ssize_t n = read(c->fd, c->in + c->in_len, INBUF - c->in_len);
        if (n > 0) {
            c->in_len += n;
            while (take_response(c)) {
                if (c->close_after) { drop(c); return; }
            }
            continue;
        }
        if (n < 0 && errno == EAGAIN) return;
        /* closed or reset: an error only with a request on it */
        if (c->state == BUSY) socket_errors++;
        drop(c);
        return;
    }
}

int main(int argc, char **argv) {
    if (argc != 9) {
        fprintf(stderr, "usage: %s HOST PORT PATH BODY_FILE RATE SECONDS MAX_CONNECTIONS "
                "TIMEOUT_MS\n", argv[0]);
        return 2;
    }
    FILE *f = fopen(argv[4], "rb");
    if (!f) { perror(argv[4]); return 2; }
    char body[65536];
    size_t body_len = fread(body, 1, sizeof body, f);
    fclose(f);
    req = malloc(body_len + 512);
    req_len = sprintf(req, "POST %s HTTP/1.1\r\nHost: %s:%s\r\nContent-Type: application/json"
                      "\r\nContent-Length: %zu\r\n\r\n", argv[3], argv[1], argv[2], body_len);
    memcpy(req + req_len, body, body_len);
    req_len += body_len;
    double rate = atof(argv[5]), seconds = atof(argv[6]);
    max_conns = atoi(argv[7]);
    timeout_s = atof(argv[8]) / 1e3;
    addr.sin_family = AF_INET;
    addr.sin_port = htons(atoi(argv[2]));
    inet_pton(AF_INET, argv[1], &addr.sin_addr);
    conns = calloc(max_conns, sizeof(conn_t));
    ep = epoll_create1(0);

    long scheduled = 0, total = (long)(rate * seconds);
    double *pending = malloc(sizeof(double) * (total + 1));
    long head = 0, tail = 0; /* pending[head..tail): scheduled, not yet sent */
    double t0 = now(), end = t0 + seconds;
    struct epoll_event evs[256];
    for (;;) {
        double t = now();
        while (scheduled < total && t0 + scheduled / rate <= t)
            pending[tail++] = t0 + scheduled++ / rate;
        while (head < tail && t - pending[head] > timeout_s) { timed_out++; head++; }
        for (int i = 0; i < nconns && head < tail; i++)
            if (conns[i].state == IDLE) start(&conns[i], pending[head++]);
        int busy = 0, connecting = 0;
        for (int i = 0; i < nconns; i++) {
            conn_t *c = &conns[i];
            if (c->state == BUSY && t - c->sched > timeout_s) { timed_out++; drop(c); }
            else busy += c->state == BUSY;
            connecting += c->state == CONNECTING;
        }
        /* one new connection per request left waiting (taken when it is up) */
        while (tail - head > connecting && open_conn()) connecting++;
        if (t > end && head == tail && busy == 0) break;
        if (t > end + timeout_s + 1.0) break;
        int wait_ms = scheduled < total ? (int)((t0 + scheduled / rate - t) * 1e3) : 1;
        if (wait_ms < 0) wait_ms = 0;
        if (wait_ms > 1) wait_ms = 1;
        int n = epoll_wait(ep, evs, 256, wait_ms);
        for (int i = 0; i < n; i++) on_event(evs[i].data.ptr, evs[i].events);
    }
    timed_out += tail - head;
    printf("{\"scheduled\": %ld, \"sent\": %ld, \"timed_out\": %ld, \"socket_errors\": %ld, "
           "\"connections\": %d, \"retry_after_503\": %ld, \"seconds\": %.3f, \"status\": {",
           scheduled, sent, timed_out, socket_errors, opened, retry_after, seconds);
    int first = 1;
    for (int s = 0; s < MAXSTATUS; s++) {
        if (!answered[s]) continue;
        qsort(lat[s].v, lat[s].n, sizeof(double), cmp);
        printf("%s\"%d\": {\"n\": %ld, \"p50_ms\": %.3f, \"p99_ms\": %.3f}", first ? "" : ", ",
               s, answered[s], quantile(&lat[s], 0.5), quantile(&lat[s], 0.99));
        first = 0;
    }
    printf("}}\n");
    return 0;
}
