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
} Field;

static PyObject *parse(PyObject *self, PyObject *args) {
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
    if (nf == k) {  /* every field a number: one row-major n x k float64 block, as the generic path's np.array */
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
            fd->data = PyByteArray_AS_STRING(block) + f * 8;
            fd->stride = k * 8;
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
                PyObject *str = PyUnicode_DecodeUTF8(s + p + 1, q - p - 1, "strict");
                if (str == NULL) { PyErr_Clear(); goto mismatch; }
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

static PyMethodDef methods[] = {
    {"parse", parse, METH_VARARGS,
     "parse(buf, starts, ends, keys, kinds) -> tuple of columns (one float64 block when every kind is 'f'), or None "
     "when a message is not exactly of that form"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_jsoncols", NULL, -1, methods};

PyMODINIT_FUNC PyInit__jsoncols(void) { return PyModule_Create(&module); }
