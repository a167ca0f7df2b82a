// Summarise an MCAP file with @mcap/core (the TypeScript implementation), as JSON on stdout.
// Usage: node read_mcap.mjs FILE.mcap
// Reads it twice: indexed (summary, chunk indexes) and streamed (record by record), decompressing zstd chunks
// with fzstd; per topic it reports the message count, the sorted log times and a SHA-256 over the sorted
// message payloads, so the Python side can compare the bytes without caring about order.
import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";

const decompressHandlers = {
  zstd: (buffer, decompressedSize) => decompress(buffer, new Uint8Array(Number(decompressedSize))),
};

function fileReadable(handle, size) {
  return {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buf = new Uint8Array(Number(length));
      const { bytesRead } = await handle.read(buf, 0, Number(length), Number(offset));
      if (bytesRead !== Number(length)) throw new Error(`short read at ${offset}`);
      return buf;
    },
  };
}

function topicSummary(byTopic) {
  const out = {};
  for (const [topic, msgs] of Object.entries(byTopic)) {
    const payloads = msgs.map((m) => Buffer.from(m.data).toString("base64")).sort();
    const hash = createHash("sha256");
    for (const p of payloads) hash.update(p + "\n");
    let jsonErrors = 0;
    for (const m of msgs) {
      try {
        const obj = JSON.parse(new TextDecoder("utf-8", { fatal: true }).decode(m.data));
        if (typeof obj !== "object" || obj === null || Array.isArray(obj)) jsonErrors += 1;
      } catch {
        jsonErrors += 1;
      }
    }
    out[topic] = {
      count: msgs.length,
      sha256: hash.digest("hex"),
      json_errors: jsonErrors,
      first_log_time: msgs.length ? msgs.reduce((a, m) => (m.logTime < a ? m.logTime : a), msgs[0].logTime).toString() : null,
      last_log_time: msgs.length ? msgs.reduce((a, m) => (m.logTime > a ? m.logTime : a), msgs[0].logTime).toString() : null,
    };
  }
  return out;
}

async function indexed(path) {
  const handle = await open(path, "r");
  try {
    const { size } = await handle.stat();
    const reader = await McapIndexedReader.Initialize({ readable: fileReadable(handle, size), decompressHandlers });
    const channels = [...reader.channelsById.values()].map((ch) => {
      const schema = reader.schemasById.get(ch.schemaId);
      let schemaType = null;
      try {
        schemaType = JSON.parse(new TextDecoder().decode(schema.data)).type ?? null;
      } catch {
        schemaType = "unparseable";
      }
      return {
        topic: ch.topic,
        message_encoding: ch.messageEncoding,
        schema_name: schema ? schema.name : null,
        schema_encoding: schema ? schema.encoding : null,
        schema_type: schemaType,
      };
    });
    const byTopic = Object.fromEntries(channels.map((c) => [c.topic, []]));
    let ordered = true;
    let last = -1n;
    for await (const msg of reader.readMessages({ validateCrcs: true })) {
      byTopic[reader.channelsById.get(msg.channelId).topic].push(msg);
      if (msg.logTime < last) ordered = false;
      last = msg.logTime;
    }
    const metadata = {};
    for await (const md of reader.readMetadata()) metadata[md.name] = Object.fromEntries(md.metadata);
    return {
      header: { profile: reader.header.profile, library: reader.header.library },
      channels,
      statistics_message_count: reader.statistics ? reader.statistics.messageCount.toString() : null,
      chunk_count: reader.chunkIndexes.length,
      chunk_compressions: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
      log_time_ordered: ordered,
      topics: topicSummary(byTopic),
      metadata,
    };
  } finally {
    await handle.close();
  }
}

async function streamed(path) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(new Uint8Array(await readFile(path)));
  const topicOf = new Map();
  const byTopic = {};
  let footer = false;
  for (let rec; (rec = reader.nextRecord()); ) {
    if (rec.type === "Channel") {
      topicOf.set(rec.id, rec.topic);
      byTopic[rec.topic] ??= [];
    } else if (rec.type === "Message") {
      byTopic[topicOf.get(rec.channelId)].push(rec);
    } else if (rec.type === "Footer") {
      footer = true;
    }
  }
  return { done: reader.done(), footer, topics: topicSummary(byTopic) };
}

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_mcap.mjs FILE.mcap");
  process.exit(2);
}
try {
  const out = { indexed: await indexed(path), streamed: await streamed(path) };
  process.stdout.write(JSON.stringify(out) + "\n");
} catch (err) {
  console.error(`read_mcap: ${err && err.message ? err.message : err}`);
  process.exit(1);
}
