#!/usr/bin/env node
// Read an online-wiener MCAP recording with the official TypeScript reader @mcap/core.
//
//   node read.js FILE.mcap            -> one JSON line on stdout
//
// Two passes, both with CRC validation:
//   indexed: McapIndexedReader (summary section, chunk and message indexes), as Foxglove reads files;
//   stream:  McapStreamReader (every record in file order; data-section CRC checked by the reader).
// For each topic: message count, first and last `seq` of the decoded JSON messages, and the
// number of JSON messages whose `seq` is not increasing. Exit 1 (message on stderr) on any error.
"use strict";

const fs = require("node:fs");
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

const decoder = new TextDecoder();

function tally(byTopic, topic, data) {
  const entry = (byTopic[topic] ??= { count: 0, firstSeq: null, lastSeq: null, nonIncreasing: 0 });
  const msg = JSON.parse(decoder.decode(data));
  if (entry.lastSeq !== null && !(msg.seq > entry.lastSeq)) entry.nonIncreasing += 1;
  if (entry.firstSeq === null) entry.firstSeq = msg.seq;
  entry.lastSeq = msg.seq;
  entry.count += 1;
}

async function readIndexed(path, decompressHandlers) {
  const handle = await fs.promises.open(path, "r");
  try {
    const size = BigInt((await handle.stat()).size);
    const readable = {
      size: async () => size,
      read: async (offset, length) => {
        const buf = Buffer.alloc(Number(length));
        await handle.read(buf, 0, Number(length), Number(offset));
        return buf;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const byTopic = {};
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      tally(byTopic, reader.channelsById.get(message.channelId).topic, message.data);
    }
    const metadata = {};
    for await (const record of reader.readMetadata({ name: "online-wiener" })) {
      for (const [k, v] of record.metadata) metadata[k] = v;
    }
    const schemas = [...reader.schemasById.values()].map((s) => ({ name: s.name, encoding: s.encoding }));
    return {
      library: reader.header.library,
      chunks: reader.chunkIndexes.length,
      statisticsMessageCount: Number(reader.statistics?.messageCount ?? -1),
      schemas,
      metadata,
      topics: byTopic,
    };
  } finally {
    await handle.close();
  }
}

function readStream(path, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(fs.readFileSync(path));
  const channels = new Map();
  const byTopic = {};
  let records = 0;
  for (let record; (record = reader.nextRecord()); ) {
    records += 1;
    if (record.type === "Channel") channels.set(record.id, record.topic);
    if (record.type === "Message") tally(byTopic, channels.get(record.channelId), record.data);
  }
  return { records, done: reader.done(), topics: byTopic };
}

async function main() {
  const path = process.argv[2];
  if (!path) throw new Error("usage: node read.js FILE.mcap");
  await zstd.isLoaded;
  const decompressHandlers = {
    zstd: (buffer, decompressedSize) => zstd.decompress(buffer, Number(decompressedSize)),
  };
  const indexed = await readIndexed(path, decompressHandlers);
  const stream = readStream(path, decompressHandlers);
  process.stdout.write(JSON.stringify({ file: path, indexed, stream }) + "\n");
}

main().catch((err) => {
  process.stderr.write(`read.js: ${err && err.message ? err.message : err}\n`);
  process.exit(1);
});
