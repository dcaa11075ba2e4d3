/* The layouts the ctypes mirrors are checked against at load (native.check_layout): for a
 * struct and an X-macro list of its fields, MH_LAYOUT defines <type>_layout, which reports
 * the struct's size and each field's offset and size (offsetof, sizeof), and the fields'
 * names. Included by every C source that Python reaches through a ctypes Structure. */
#ifndef MH_LAYOUT_H
#define MH_LAYOUT_H
#include <stddef.h>
#include <stdint.h>

#define MH_OFFSET_SIZE(type, field) (int64_t)offsetof(type, field), (int64_t)sizeof(((type *)0)->field),
#define MH_NAME(type, field) #field ","
#define MH_LAYOUT(type, FIELDS)                                                           \
    int64_t type##_layout(int64_t *out, int64_t capacity, const char **names) {          \
        static const int64_t layout[] = {(int64_t)sizeof(type), FIELDS(MH_OFFSET_SIZE)}; \
        const int64_t n = (int64_t)(sizeof layout / sizeof layout[0]);                   \
        for (int64_t k = 0; k < n && k < capacity; ++k) out[k] = layout[k];              \
        *names = FIELDS(MH_NAME);                                                         \
        return n;                                                                         \
    }

#endif
