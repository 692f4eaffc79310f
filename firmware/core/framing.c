/*
 * Framing: CRC-16/CCITT-FALSE, COBS, the frame encoder and the resynchronising decoder
 * (serial_protocol.md section 2). A frame is 0x00 | COBS(type | seq | payload | crc) | 0x00.
 */
#include "gaitlab_fw.h"

uint16_t glfw_crc16(const uint8_t *data, size_t n)
{
    /* Bitwise, not a 512-byte table: a frame is at most 77 bytes, and flash is scarcer. */
    uint16_t crc = 0xFFFFu;
    while (n--) {
        crc ^= (uint16_t)((uint16_t)(*data++) << 8);
        for (int i = 0; i < 8; i++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t glfw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0; /* where the current block's code byte goes */
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
            continue;
        }
        out[o++] = in[i];
        if (++code == 0xFF) {
            /* A full block of 254 non-zero bytes: no implied zero after it. */
            out[code_at] = code;
            code_at = o++;
            code = 1;
        }
    }
    out[code_at] = code;
    return o;
}

int glfw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i];
        size_t end = i + code;
        if (code == 0 || end > n) {
            return -1;
        }
        for (size_t k = i + 1; k < end; k++) {
            out[o++] = in[k];
        }
        if (code != 0xFF && end < n) {
            out[o++] = 0;
        }
        i = end;
    }
    return (int)o;
}

size_t glfw_encode_frame(const glfw_message *m, uint8_t *out, size_t cap)
{
    uint8_t body[3 + GLFW_MAX_PAYLOAD + 2];
    int size = glfw_payload_size(m->type);
    if (size < 0) {
        return 0;
    }
    size_t n = 3 + (size_t)size + 2;
    size_t wire = n + 1 + n / 254 + 2;
    if (wire > cap) {
        return 0;
    }
    body[0] = m->type;
    body[1] = (uint8_t)(m->seq & 0xFFu);
    body[2] = (uint8_t)(m->seq >> 8);
    glfw_pack_payload(m, body + 3);
    uint16_t crc = glfw_crc16(body, n - 2);
    body[n - 2] = (uint8_t)(crc & 0xFFu);
    body[n - 1] = (uint8_t)(crc >> 8);
    out[0] = 0;
    size_t len = glfw_cobs_encode(body, n, out + 1);
    out[1 + len] = 0;
    return len + 2;
}

void glfw_decoder_init(glfw_decoder *d)
{
    d->len = 0;
    d->synced = 0;
    d->discarding = 0;
}

void glfw_decoder_resync(glfw_decoder *d)
{
    glfw_decoder_init(d);
}

/* Decode one delimited, non-empty chunk. */
static void finish_chunk(const glfw_decoder *d, glfw_rx_frame *out)
{
    uint8_t body[GLFW_MAX_CHUNK];
    out->has_header = 0;
    int n = glfw_cobs_decode(d->chunk, d->len, body);
    if (n < 0) {
        out->reject = GLFW_REJECT_COBS;
        return;
    }
    if (n < GLFW_MIN_BODY) {
        out->reject = GLFW_REJECT_SHORT;
        return;
    }
    uint16_t crc = (uint16_t)(body[n - 2] | (body[n - 1] << 8));
    if (glfw_crc16(body, (size_t)n - 2) != crc) {
        out->reject = GLFW_REJECT_CRC;
        return;
    }
    out->has_header = 1;
    out->msg.type = body[0];
    out->msg.seq = (uint16_t)(body[1] | (body[2] << 8));
    out->reject = glfw_unpack_payload(body[0], body + 3, (size_t)n - 5, &out->msg);
}

int glfw_decoder_push(glfw_decoder *d, uint8_t byte, glfw_rx_frame *out)
{
    if (byte == 0) {
        int complete = d->synced && !d->discarding && d->len > 0;
        if (complete) {
            finish_chunk(d, out);
        }
        d->synced = 1;
        d->discarding = 0;
        d->len = 0;
        return complete;
    }
    if (!d->synced || d->discarding) {
        return 0;
    }
    if (d->len >= GLFW_MAX_CHUNK) {
        d->discarding = 1;
        d->len = 0;
        out->reject = GLFW_REJECT_OVERSIZE;
        out->has_header = 0;
        return 1;
    }
    d->chunk[d->len++] = byte;
    return 0;
}
