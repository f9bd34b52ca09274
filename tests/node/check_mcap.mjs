#!/usr/bin/env node
// Usage: node check_mcap.mjs FILE.mcap
// Reads FILE with @mcap/core's indexed reader (the one Foxglove uses), decodes every message of every channel
// with foxglove_check.mjs and prints one JSON report: {file, ok, profile, library, topics: {topic: {schema,
// schema_encoding, encoding, checked, messages, decoded, failed, error_count, errors}}, errors}.
// Exit status: 0 all good, 1 a message or channel failed its check, 2 the file could not be read.
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";

import { ChannelChecker, TopicReport } from "./foxglove_check.mjs";

class FileReadable {
  constructor(handle) {
    this.handle = handle;
  }
  async size() {
    return BigInt((await this.handle.stat()).size);
  }
  async read(offset, size) {
    const buffer = new Uint8Array(Number(size));
    const { bytesRead } = await this.handle.read(buffer, 0, buffer.length, Number(offset));
    if (bytesRead !== buffer.length) {
      throw new Error(`short read at ${offset}: ${bytesRead} of ${size} bytes`);
    }
    return buffer;
  }
}

async function main(path) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileReadable(handle),
      decompressHandlers: await loadDecompressHandlers(),
    });
    const reports = new Map(); // channel id -> TopicReport
    const byTopic = {};
    for (const channel of reader.channelsById.values()) {
      const schema = reader.schemasById.get(channel.schemaId);
      const report = new TopicReport(
        new ChannelChecker({
          topic: channel.topic,
          messageEncoding: channel.messageEncoding,
          schemaName: schema?.name ?? "",
          schemaEncoding: schema?.encoding ?? "",
          schemaData: schema?.data,
        }),
      );
      reports.set(channel.id, report);
      byTopic[channel.topic] = report; // the SDK writes one channel per topic
    }
    const errors = [];
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const report = reports.get(message.channelId);
      if (report === undefined) {
        errors.push(`message on unknown channel ${message.channelId}`);
        continue;
      }
      report.add(message.data);
    }
    const ok = errors.length === 0 && [...reports.values()].every((r) => r.ok);
    return {
      file: path,
      ok,
      profile: reader.header.profile,
      library: reader.header.library,
      topics: Object.fromEntries(Object.entries(byTopic).map(([topic, r]) => [topic, r.toJSON()])),
      errors,
    };
  } finally {
    await handle.close();
  }
}

const path = process.argv[2];
if (!path) {
  console.error("usage: node check_mcap.mjs FILE.mcap");
  process.exit(2);
}
main(path).then(
  (report) => {
    process.stdout.write(JSON.stringify(report, null, 1) + "\n");
    process.exit(report.ok ? 0 : 1);
  },
  (error) => {
    process.stdout.write(JSON.stringify({ file: path, ok: false, topics: {}, errors: [String(error?.stack ?? error)] }) + "\n");
    process.exit(2);
  },
);
