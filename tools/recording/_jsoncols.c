/* The messages of one channel in one MCAP chunk, parsed straight into columns: the analysis's fast path.

Why C: `bsm-hil analyze` of one hour of README command 1's recording parses ~15 M JSON messages; orjson builds
a dict per message and the reader then builds numpy columns from them, ~5 us a message in all. Our writer
(tools/recording/format.py) formats every message of a topic with one fixed field order, so a message is a known
sequence of `"key":` prefixes with one value after each. This walks that sequence and writes each value into
its column directly (~1 us a message).

It handles only what it can read exactly as the generic path would (tools/recording/reader.py: orjson, then
numpy): compact JSON, the given keys in the given order, values of the given kinds. Anything else (a space, an
escaped string, a float where an integer was, a key out of order, a number it cannot parse exactly) returns
None and the caller parses that batch the generic way, so a file written by another writer gives the same
columns, only slower. It never reads outside `buf`.

Kinds: 'f' a number or null (float64; null -> NaN; an integer literal converted as Python converts an int),
'i' an integer literal (int64), 'b' true/false, 's' a string without escapes (str), 'u' a list of at most 64
integers 0..255 (uint8 rows, zero padded; the width is returned).
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_U8_ROW 64
#define MAX_NUMBER 40

static const double POW10[23] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12,
                                 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* A JSON integer literal at s[0..n): 1 and *out when it fits an int64, 0 otherwise (also for no literal). */
static int parse_int(const char *s, Py_ssize_t n, Py_ssize_t *used, int64_t *out) {
    Py_ssize_t i = 0;
    int neg = 0;
    if (i < n && s[i] == '-') { neg = 1; i++; }
    if (i >= n || s[i] < '0' || s[i] > '9') return 0;
    if (s[i] == '0' && i + 1 < n && s[i + 1] >= '0' && s[i + 1] <= '9') return 0;  /* a leading zero */
    uint64_t v = 0;
    Py_ssize_t d0 = i;
    while (i < n && s[i] >= '0' && s[i] <= '9') {
        if (i - d0 >= 19) return 0;
        v = v * 10 + (uint64_t)(s[i] - '0');
        i++;
    }
    if (i < n && (s[i] == '.' || s[i] == 'e' || s[i] == 'E')) return 0;  /* a float literal */
    if (neg ? v > (uint64_t)INT64_MAX + 1 : v > (uint64_t)INT64_MAX) return 0;
    *out = neg ? (int64_t)(0 - v) : (int64_t)v;
    *used = i;
    return 1;
}

/* m / 10**k correctly rounded (to nearest, ties to even), 1 <= m < 2**64, 1 <= k <= 21: exact integer division
   of m * 2**s by 10**k with s chosen so that the quotient has 55 bits, then rounded to 53 with the remainder as
   the sticky bit. 1 and *out, or 0 (no such s: the caller converts the text instead). Why: a 17-digit mantissa
   is over 2**53, beyond the one-operation fast path, and about half of our writer's noisy values have one;
   Python's own conversion costs several times more. */
static int exact_div(uint64_t m, int k, double *out) {
    __uint128_t d = 1;
    for (int i = 0; i < k; i++) d *= 10;
    int bm = 64 - __builtin_clzll(m);
    uint64_t dhi = (uint64_t)(d >> 64);
    int bd = dhi ? 128 - __builtin_clzll(dhi) : 64 - __builtin_clzll((uint64_t)d);
    int s = 55 + bd - bm;
    if (s < 0 || s + bm > 128) return 0;
    __uint128_t n = (__uint128_t)m << s;
    __uint128_t q = n / d;
    int sticky = (n - q * d) != 0;
    if (q >> 55) { sticky |= (int)(q & 1); q >>= 1; s--; }  /* q in [2**54, 2**55) */
    uint64_t mant = (uint64_t)(q >> 2), rem = (uint64_t)(q & 3);
    if (rem > 2 || (rem == 2 && (sticky || (mant & 1)))) mant++;
    *out = ldexp((double)mant, 2 - s);  /* mant == 2**53 after a carry is exact as a double too */
    return 1;
}

/* A JSON number or null at s[0..n) as the generic path has it: 1 and *out, or 0 (not one it reads exactly). */
static int parse_number(const char *s, Py_ssize_t n, Py_ssize_t *used, double *out) {
    if (n >= 4 && memcmp(s, "null", 4) == 0) { *out = Py_NAN; *used = 4; return 1; }
    Py_ssize_t i = 0;
    int neg = 0, is_float = 0;
    if (i < n && s[i] == '-') { neg = 1; i++; }
    if (i >= n || s[i] < '0' || s[i] > '9') return 0;
    if (s[i] == '0' && i + 1 < n && s[i + 1] >= '0' && s[i + 1] <= '9') return 0;
    uint64_t m = 0;
    int digits = 0, exp10 = 0;
    while (i < n && s[i] >= '0' && s[i] <= '9') {
        if (digits < 19) { m = m * 10 + (uint64_t)(s[i] - '0'); if (m) digits++; } else { exp10++; digits++; }
        i++;
    }
    if (i < n && s[i] == '.') {
        is_float = 1;
        i++;
        if (i >= n || s[i] < '0' || s[i] > '9') return 0;
        while (i < n && s[i] >= '0' && s[i] <= '9') {
            if (digits < 19) { m = m * 10 + (uint64_t)(s[i] - '0'); if (m) digits++; exp10--; } else digits++;
            i++;
        }
    }
    if (i < n && (s[i] == 'e' || s[i] == 'E')) {
        is_float = 1;
        i++;
        int eneg = 0, e = 0;
        if (i < n && (s[i] == '+' || s[i] == '-')) { eneg = s[i] == '-'; i++; }
        if (i >= n || s[i] < '0' || s[i] > '9') return 0;
        while (i < n && s[i] >= '0' && s[i] <= '9') {
            if (e < 100000) e = e * 10 + (s[i] - '0');
            i++;
        }
        exp10 += eneg ? -e : e;
    }
    if (i > MAX_NUMBER) return 0;
    *used = i;
    if (!is_float) {  /* an int: Python's int -> float (exact below 2**53; else as PyLong_AsDouble rounds) */
        if (digits <= 19 && m <= (1ULL << 53) && exp10 == 0) { *out = (double)m * (neg ? -1.0 : 1.0); if (m == 0) *out = 0.0; return 1; }
        char tmp[MAX_NUMBER + 1];
        memcpy(tmp, s, (size_t)i);
        tmp[i] = 0;
        PyObject *v = PyLong_FromString(tmp, NULL, 10);
        if (v == NULL) { PyErr_Clear(); return 0; }
        double d = PyLong_AsDouble(v);
        Py_DECREF(v);
        if (d == -1.0 && PyErr_Occurred()) { PyErr_Clear(); return 0; }
        *out = d;
        return 1;
    }
    if (digits <= 19 && m <= (1ULL << 53) && exp10 >= -22 && exp10 <= 22) {  /* exact: one correctly rounded operation */
        double d = (double)m;
        d = exp10 < 0 ? d / POW10[-exp10] : d * POW10[exp10];
        *out = neg ? -d : d;
        return 1;
    }
    if (digits <= 19 && m > 0 && exp10 < 0 && exp10 >= -21) {
        double d;
        if (exact_div(m, -exp10, &d)) { *out = neg ? -d : d; return 1; }
    }
    char tmp[MAX_NUMBER + 1];  /* else Python's own correctly rounded conversion */
    memcpy(tmp, s, (size_t)i);
    tmp[i] = 0;
    char *end = NULL;
    double d = PyOS_string_to_double(tmp, &end, NULL);
    if (d == -1.0 && PyErr_Occurred()) { PyErr_Clear(); return 0; }
    if (end != tmp + i || isinf(d)) return 0;
    *out = d;
    return 1;
}

typedef struct {
    char kind;
    const char *key;
    Py_ssize_t key_len;
    PyObject *out;       /* bytearray (f, i, b, u) or list (s) */
    char *data;
    Py_ssize_t stride;   /* bytes from one row's value to the next's */
    Py_ssize_t width;    /* u: the widest row */
    const char *prev;    /* s: the row before's text, whose str is reused when this row's is the same */
    Py_ssize_t prev_len;
} Field;

static PyObject *parse(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer buf, starts, ends;
    PyObject *keys;
    const char *kinds;
    Py_ssize_t nkinds;
    if (!PyArg_ParseTuple(args, "y*y*y*O!y#", &buf, &starts, &ends, &PyTuple_Type, &keys, &kinds, &nkinds))
        return NULL;
    PyObject *result = NULL, *block = NULL;
    Field *fields = NULL;
    Py_ssize_t k = PyTuple_GET_SIZE(keys), n = starts.len / 8, f = 0;
    if (nkinds != k + 1 || k < 1 || ends.len != starts.len || starts.len % 8) {
        PyErr_SetString(PyExc_ValueError, "kinds must be one per key plus the closing kind; starts and ends alike");
        goto done;
    }
    fields = PyMem_Calloc((size_t)k, sizeof(Field));
    if (fields == NULL) { PyErr_NoMemory(); goto done; }
    Py_ssize_t nf = 0;
    for (f = 0; f < k; f++) nf += kinds[f] == 'f';
    if (nf == k) {  /* every field a number: one k x n float64 block (the generic path's columns, contiguous) */
        block = PyByteArray_FromStringAndSize(NULL, n * k * 8);
        if (block == NULL) goto done;
    }
    for (f = 0; f < k; f++) {
        PyObject *key = PyTuple_GET_ITEM(keys, f);
        if (!PyBytes_Check(key)) { PyErr_SetString(PyExc_TypeError, "keys must be bytes"); goto done; }
        Field *fd = &fields[f];
        fd->kind = kinds[f];
        fd->key = PyBytes_AS_STRING(key);
        fd->key_len = PyBytes_GET_SIZE(key);
        Py_ssize_t item = fd->kind == 'b' ? 1 : fd->kind == 'u' ? MAX_U8_ROW : 8;
        fd->stride = item;
        if (block != NULL) {
            fd->data = PyByteArray_AS_STRING(block) + f * n * 8;
            fd->stride = 8;
            continue;
        }
        if (fd->kind == 's') fd->out = PyList_New(n);
        else if (strchr("fibu", fd->kind) && fd->kind) {
            fd->out = PyByteArray_FromStringAndSize(NULL, n * item);
            if (fd->out != NULL) {
                fd->data = PyByteArray_AS_STRING(fd->out);
                if (fd->kind == 'u') memset(fd->data, 0, (size_t)(n * item));
            }
        } else { PyErr_Format(PyExc_ValueError, "unknown kind %c", fd->kind); goto done; }
        if (fd->out == NULL) goto done;
    }
    const char *b = buf.buf;
    const int64_t *st = starts.buf, *en = ends.buf;
    char close = kinds[k];
    for (Py_ssize_t r = 0; r < n; r++) {
        int64_t a = st[r], z = en[r];
        if (a < 0 || z < a || z > buf.len) goto mismatch;
        const char *s = b + a;
        Py_ssize_t len = (Py_ssize_t)(z - a), p = 0;
        for (f = 0; f < k; f++) {
            Field *fd = &fields[f];
            if (len - p < fd->key_len || memcmp(s + p, fd->key, (size_t)fd->key_len) != 0) goto mismatch;
            p += fd->key_len;
            Py_ssize_t used = 0;
            switch (fd->kind) {
            case 'f': {
                double d;
                if (!parse_number(s + p, len - p, &used, &d)) goto mismatch;
                memcpy(fd->data + r * fd->stride, &d, 8);
                break;
            }
            case 'i': {
                int64_t v;
                if (!parse_int(s + p, len - p, &used, &v)) goto mismatch;
                memcpy(fd->data + r * fd->stride, &v, 8);
                break;
            }
            case 'b':
                if (len - p >= 4 && memcmp(s + p, "true", 4) == 0) { fd->data[r] = 1; used = 4; }
                else if (len - p >= 5 && memcmp(s + p, "false", 5) == 0) { fd->data[r] = 0; used = 5; }
                else goto mismatch;
                break;
            case 's': {
                if (p >= len || s[p] != '"') goto mismatch;
                Py_ssize_t q = p + 1;
                while (q < len && s[q] != '"') {
                    if (s[q] == '\\' || (unsigned char)s[q] < 0x20) goto mismatch;
                    q++;
                }
                if (q >= len) goto mismatch;
                PyObject *str;
                if (r > 0 && fd->prev_len == q - p - 1 && memcmp(fd->prev, s + p + 1, (size_t)fd->prev_len) == 0) {
                    str = PyList_GET_ITEM(fd->out, r - 1);  /* the same text as the row before: one object */
                    Py_INCREF(str);
                } else {
                    str = PyUnicode_DecodeUTF8(s + p + 1, q - p - 1, "strict");
                    if (str == NULL) { PyErr_Clear(); goto mismatch; }
                }
                fd->prev = s + p + 1;
                fd->prev_len = q - p - 1;
                PyList_SET_ITEM(fd->out, r, str);
                used = q + 1 - p;
                break;
            }
            case 'u': {
                if (p >= len || s[p] != '[') goto mismatch;
                Py_ssize_t q = p + 1, w = 0;
                unsigned char *row = (unsigned char *)fd->data + r * MAX_U8_ROW;
                if (q < len && s[q] == ']') q++;
                else for (;;) {
                    Py_ssize_t u = 0;
                    int64_t v;
                    if (w >= MAX_U8_ROW || !parse_int(s + q, len - q, &u, &v) || v < 0 || v > 255 || s[q] == '-')
                        goto mismatch;
                    row[w++] = (unsigned char)v;
                    q += u;
                    if (q < len && s[q] == ',') { q++; continue; }
                    if (q < len && s[q] == ']') { q++; break; }
                    goto mismatch;
                }
                if (w > fd->width) fd->width = w;
                used = q - p;
                break;
            }
            }
            p += used;
        }
        if (p != len - 1 || s[p] != close) goto mismatch;
    }
    if (block != NULL) {
        result = block;
        block = NULL;
        goto done;
    }
    result = PyTuple_New(k);
    if (result == NULL) goto done;
    for (f = 0; f < k; f++) {
        Field *fd = &fields[f];
        PyObject *item = fd->kind == 'u' ? Py_BuildValue("(On)", fd->out, fd->width) : (Py_INCREF(fd->out), fd->out);
        if (item == NULL) { Py_CLEAR(result); goto done; }
        PyTuple_SET_ITEM(result, f, item);
    }
    goto done;
mismatch:
    result = Py_None;
    Py_INCREF(result);
done:
    Py_XDECREF(block);
    if (fields != NULL) {
        for (f = 0; f < k; f++) Py_XDECREF(fields[f].out);
        PyMem_Free(fields);
    }
    PyBuffer_Release(&buf);
    PyBuffer_Release(&starts);
    PyBuffer_Release(&ends);
    return result;
}

/* u64_at(buf, offsets) -> bytearray of the little-endian uint64 at each offset (an MCAP record's length or time),
   or None when an offset is outside buf: numpy's gather of 8 bytes each costs ~10x more. */
static PyObject *u64_at(PyObject *self, PyObject *args) {
    Py_buffer buf, offs;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*", &buf, &offs)) return NULL;
    Py_ssize_t n = offs.len / 8;
    PyObject *out = PyByteArray_FromStringAndSize(NULL, n * 8);
    if (out != NULL) {
        const int64_t *o = offs.buf;
        char *d = PyByteArray_AS_STRING(out);
        for (Py_ssize_t i = 0; i < n; i++) {
            if (o[i] < 0 || o[i] > buf.len - 8) { Py_DECREF(out); out = Py_None; Py_INCREF(out); break; }
            memcpy(d + i * 8, (const char *)buf.buf + o[i], 8);
        }
    }
    PyBuffer_Release(&buf);
    PyBuffer_Release(&offs);
    return out;
}

/* walk_chunk(chunk, index_pairs) -> (ids, counts, offsets, ends, log_times, sequences) or None.

The message records of a decompressed chunk, grouped by channel id (ascending; file order within one), as the
reader's numpy path finds them: `offsets` (record starts), `ends` (start + 9 + declared length), the log time
and the sequence, int64 each. `index_pairs` are the chunk's MessageIndex entries as read, (log time, offset)
little-endian u64 pairs (empty when the chunk has none): their offsets must be exactly the walked messages,
each once, else None. None too for a chunk that declares schemas or channels, a message record too short for
its header, or more than MAX_CHANNELS channels: the reader's own path then handles the chunk. */
#define MAX_CHANNELS 64
#define OP_MESSAGE 0x05
#define OP_SCHEMA 0x03
#define OP_CHANNEL 0x04

static uint64_t le64(const unsigned char *p) { uint64_t v; memcpy(&v, p, 8); return v; }

static PyObject *walk_chunk(PyObject *self, PyObject *args) {
    Py_buffer buf, index;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*", &buf, &index)) return NULL;
    PyObject *result = NULL, *arrays[4] = {NULL, NULL, NULL, NULL};
    unsigned char *seen = NULL;  /* two bitmaps: a message starts at this byte; the index named it */
    const unsigned char *b = buf.buf;
    Py_ssize_t len = buf.len, nidx = index.len / 16, n = 0, pos = 0, words = buf.len / 8 + 1;
    int ids[MAX_CHANNELS], nids = 0;
    Py_ssize_t counts[MAX_CHANNELS], fill[MAX_CHANNELS];
    if (nidx) {
        seen = PyMem_Calloc((size_t)words * 2, 1);
        if (seen == NULL) { PyErr_NoMemory(); goto done; }
    }
    while (pos + 9 <= len) {  /* pass 1: count per channel */
        unsigned char op = b[pos];
        uint64_t ln = le64(b + pos + 1);
        if (op == OP_SCHEMA || op == OP_CHANNEL) goto fallback;
        if (op == OP_MESSAGE) {
            if (pos + 31 > len) goto fallback;
            int cid = b[pos + 9] | (b[pos + 10] << 8), j;
            for (j = 0; j < nids && ids[j] != cid; j++) {}
            if (j == nids) {
                if (nids == MAX_CHANNELS) goto fallback;
                ids[nids] = cid;
                counts[nids++] = 0;
            }
            counts[j]++;
            n++;
            if (seen) seen[pos >> 3] |= (unsigned char)(1u << (pos & 7));
        }
        if (ln > (uint64_t)(len - pos - 9)) break;
        pos += 9 + (Py_ssize_t)ln;
    }
    if (nidx) {
        if (nidx != n) goto fallback;
        const unsigned char *ix = index.buf;
        unsigned char *named = seen + words;
        for (Py_ssize_t i = 0; i < nidx; i++) {
            uint64_t o = le64(ix + i * 16 + 8);
            if (o >= (uint64_t)len) goto fallback;
            unsigned char bit = (unsigned char)(1u << (o & 7));
            if (!(seen[o >> 3] & bit) || (named[o >> 3] & bit)) goto fallback;  /* not a message, or named twice */
            named[o >> 3] |= bit;
        }
    }
    for (int i = 1; i < nids; i++) {  /* ids ascending, as np.unique gives them */
        int id = ids[i];
        Py_ssize_t c = counts[i];
        int j = i - 1;
        for (; j >= 0 && ids[j] > id; j--) { ids[j + 1] = ids[j]; counts[j + 1] = counts[j]; }
        ids[j + 1] = id;
        counts[j + 1] = c;
    }
    for (int i = 0; i < 4; i++) {
        arrays[i] = PyByteArray_FromStringAndSize(NULL, n * 8);
        if (arrays[i] == NULL) goto done;
    }
    int64_t *off = (int64_t *)PyByteArray_AS_STRING(arrays[0]), *end = (int64_t *)PyByteArray_AS_STRING(arrays[1]);
    int64_t *lt = (int64_t *)PyByteArray_AS_STRING(arrays[2]), *sq = (int64_t *)PyByteArray_AS_STRING(arrays[3]);
    Py_ssize_t acc = 0;
    for (int i = 0; i < nids; i++) { fill[i] = acc; acc += counts[i]; }
    pos = 0;
    while (pos + 9 <= len) {  /* pass 2: the same walk, filling */
        uint64_t ln = le64(b + pos + 1);
        if (b[pos] == OP_MESSAGE) {
            int cid = b[pos + 9] | (b[pos + 10] << 8), j;
            for (j = 0; ids[j] != cid; j++) {}
            Py_ssize_t k = fill[j]++;
            uint32_t s32;
            memcpy(&s32, b + pos + 11, 4);
            off[k] = pos;
            end[k] = (int64_t)((uint64_t)pos + 9 + ln);
            lt[k] = (int64_t)le64(b + pos + 15);
            sq[k] = s32;
        }
        if (ln > (uint64_t)(len - pos - 9)) break;
        pos += 9 + (Py_ssize_t)ln;
    }
    PyObject *idl = PyList_New(nids), *cnl = PyList_New(nids);
    if (idl == NULL || cnl == NULL) { Py_XDECREF(idl); Py_XDECREF(cnl); goto done; }
    for (int i = 0; i < nids; i++) {
        PyList_SET_ITEM(idl, i, PyLong_FromLong(ids[i]));
        PyList_SET_ITEM(cnl, i, PyLong_FromSsize_t(counts[i]));
    }
    result = Py_BuildValue("(NNOOOO)", idl, cnl, arrays[0], arrays[1], arrays[2], arrays[3]);
    goto done;
fallback:
    result = Py_None;
    Py_INCREF(result);
done:
    for (int i = 0; i < 4; i++) Py_XDECREF(arrays[i]);
    PyMem_Free(seen);
    PyBuffer_Release(&buf);
    PyBuffer_Release(&index);
    return result;
}

static PyMethodDef methods[] = {
    {"walk_chunk", walk_chunk, METH_VARARGS,
     "walk_chunk(chunk, index_pairs) -> (ids, counts, offsets, ends, log_times, sequences) or None"},
    {"u64_at", u64_at, METH_VARARGS, "u64_at(buf, offsets) -> bytearray of the uint64 at each offset, or None"},
    {"parse", parse, METH_VARARGS,
     "parse(buf, starts, ends, keys, kinds) -> tuple of columns (one float64 block when every kind is 'f'), or None "
     "when a message is not exactly of that form"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_jsoncols", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__jsoncols(void) { return PyModule_Create(&module); }
