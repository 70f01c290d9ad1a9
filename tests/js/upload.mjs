// Upload one file to navloc with the real tus-js-client (Node), for tests/app/test_tus_js.py.
//
//   node upload.mjs --endpoint URL --file PATH --key KEY [--chunk-size BYTES]
//                   [--meta key=value ...] [--upload-url URL] [--stall-at BYTE]
//
// Prints one JSON object per line on stdout:
//   {"event":"url","url":...}                        the upload URL, once the server made it
//   {"event":"progress","chunk":n,"accepted":a,"total":t}   after each PATCH the server acked
//   {"event":"stalled","offset":b}                   the PATCH in flight stopped sending at b
//   {"event":"success","url":...,"offset":o}         done (o: last acked offset); exit 0
//   {"event":"error","message":...}                  failed; exit 1
//
// --upload-url resumes an existing upload: tus-js-client HEADs it for the offset.
// --stall-at makes the PATCH that covers byte BYTE send the bytes before it and then hang
// mid-body (a frozen app): the test kills the process there, deterministically mid-PATCH.

import { open } from 'node:fs/promises'
import { createReadStream } from 'node:fs'
import { Readable } from 'node:stream'
import { parseArgs } from 'node:util'

import tus from 'tus-js-client'

const { values } = parseArgs({
  options: {
    endpoint: { type: 'string' },
    file: { type: 'string' },
    key: { type: 'string' },
    'chunk-size': { type: 'string', default: String(64 * 1024) },
    meta: { type: 'string', multiple: true, default: [] },
    'upload-url': { type: 'string' },
    'stall-at': { type: 'string' },
  },
})

function emit(event) {
  process.stdout.write(`${JSON.stringify(event)}\n`)
}

function fail(message) {
  emit({ event: 'error', message })
  process.exit(1)
}

if (!values.file || !values.key || !(values.endpoint || values['upload-url'])) {
  fail('usage: upload.mjs --endpoint URL --file PATH --key KEY [--upload-url URL] ...')
}

const metadata = {}
for (const pair of values.meta) {
  const eq = pair.indexOf('=')
  if (eq < 1) fail(`--meta ${JSON.stringify(pair)} is not key=value`)
  metadata[pair.slice(0, eq)] = pair.slice(eq + 1)
}

const stallAt = values['stall-at'] === undefined ? null : Number(values['stall-at'])

// The default Node file reader, except that the chunk covering `stallAt` stops after it.
class StallingFileReader {
  async openFile(input) {
    const path = input.path.toString()
    const handle = await open(path, 'r')
    const { size } = await handle.stat()
    await handle.close()
    return {
      size,
      slice: (start, end) => {
        const stop = Math.min(end, size)
        let value
        if (stallAt !== null && start < stallAt && stallAt < stop) {
          value = stallingStream(path, start, stallAt)
        } else {
          value = createReadStream(path, { start, end: stop - 1 })
        }
        // Content-Length is the whole chunk's, so the server waits for bytes that never come.
        value.size = stop - start
        return Promise.resolve({ value, done: stop >= size })
      },
      close: () => {},
    }
  }
}

function stallingStream(path, start, stallAt) {
  const stream = new Readable({ read() {} })
  ;(async () => {
    const handle = await open(path, 'r')
    const buffer = Buffer.alloc(stallAt - start)
    await handle.read(buffer, 0, buffer.length, start)
    await handle.close()
    stream.push(buffer) // and never push(null): the body stays unfinished
    // Report once the bytes have left this stream for the socket.
    const timer = setInterval(() => {
      if (stream.readableLength === 0) {
        clearInterval(timer)
        setTimeout(() => emit({ event: 'stalled', offset: stallAt }), 100)
      }
    }, 10)
  })()
  return stream
}

let chunk = 0
let lastAccepted = null
const upload = new tus.Upload(createReadStream(values.file), {
  endpoint: values.endpoint,
  uploadUrl: values['upload-url'] ?? null,
  chunkSize: Number(values['chunk-size']),
  metadata,
  headers: { Authorization: `Bearer ${values.key}` },
  // A resumed PATCH may meet the killed one's lock (423) or an offset moved since HEAD (409);
  // tus-js-client retries both after these delays, HEADing for the offset again.
  retryDelays: [0, 200, 500, 1000, 2000, 4000],
  fileReader: new StallingFileReader(),
  storeFingerprintForResuming: false,
  onUploadUrlAvailable: () => emit({ event: 'url', url: upload.url }),
  onChunkComplete: (chunkSize, accepted, total) => {
    chunk += 1
    lastAccepted = accepted
    emit({ event: 'progress', chunk, chunk_bytes: chunkSize, accepted, total })
  },
  onSuccess: () => {
    emit({ event: 'success', url: upload.url, offset: lastAccepted })
    process.exit(0)
  },
  onError: (error) => fail(String(error)),
})

upload.start()
