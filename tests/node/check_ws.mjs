#!/usr/bin/env node
// Usage: node check_ws.mjs ws://HOST:PORT [--seconds S] [--min-per-channel N]
// Connects with @foxglove/ws-protocol's FoxgloveClient (the client of Foxglove's app), subscribes to every
// channel the server advertises (also ones advertised later), decodes and validates every message with
// foxglove_check.mjs for S seconds (default 3), then prints one JSON report: {url, ok, server, seconds,
// topics: {topic: {schema, schema_encoding, encoding, checked, messages, decoded, failed, error_count, errors,
// first_receive_ms}}, errors}. first_receive_ms counts from the connection's opening.
// Exit status: 0 all good, 1 a message failed its check or a channel got fewer than N messages (default 1),
// 2 no connection.
import WebSocket from "ws";
import wsProtocol from "@foxglove/ws-protocol";

import { ChannelChecker, TopicReport } from "./foxglove_check.mjs";

const { FoxgloveClient } = wsProtocol; // a CommonJS package

// The Foxglove SDK's server (and foxglove_bridge >= 3) accepts only "foxglove.sdk.v1", the same protocol as
// ws-protocol's "foxglove.websocket.v1" under a new name (FoxgloveClient >= 0.7.5 leaves the choice to the
// socket); the app offers both, and so does this check. The report says which one the server chose.
const SUBPROTOCOLS = ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL];

function parseArgs(argv) {
  const args = { url: undefined, seconds: 3, minPerChannel: 1 };
  for (let i = 0; i < argv.length; i++) {
    if (argv[i] === "--seconds") {
      args.seconds = Number(argv[++i]);
    } else if (argv[i] === "--min-per-channel") {
      args.minPerChannel = Number(argv[++i]);
    } else if (args.url === undefined) {
      args.url = argv[i];
    } else {
      throw new Error(`unexpected argument ${argv[i]}`);
    }
  }
  if (!args.url || !Number.isFinite(args.seconds) || !Number.isInteger(args.minPerChannel)) {
    throw new Error("usage: node check_ws.mjs ws://HOST:PORT [--seconds S] [--min-per-channel N]");
  }
  return args;
}

function schemaBytes(channel) {
  // The protocol carries binary schemas (protobuf FileDescriptorSets) as base64, text schemas as they are.
  const binary = channel.encoding === "protobuf" || ["protobuf", "flatbuffer"].includes(channel.schemaEncoding);
  return binary ? Buffer.from(channel.schema, "base64") : new TextEncoder().encode(channel.schema);
}

function schemaEncoding(channel) {
  // Before schemaEncoding existed, the message encoding implied it.
  if (channel.schemaEncoding !== undefined) {
    return channel.schemaEncoding;
  }
  return { protobuf: "protobuf", json: channel.schema ? "jsonschema" : "" }[channel.encoding] ?? "";
}

function run({ url, seconds, minPerChannel }) {
  return new Promise((resolve) => {
    const started = performance.now();
    let openedAt;
    let server;
    let subprotocol;
    const errors = [];
    const byTopic = {};
    const bySubscription = new Map(); // subscription id -> {report, firstMs}
    const ws = new WebSocket(url, SUBPROTOCOLS);
    const client = new FoxgloveClient({ ws });
    let finished = false;

    const finish = (status) => {
      if (finished) {
        return;
      }
      finished = true;
      const topics = {};
      for (const [topic, entry] of Object.entries(byTopic)) {
        const json = entry.report.toJSON();
        json.first_receive_ms = entry.firstMs;
        if (json.messages < minPerChannel) {
          json.errors.push(`${json.messages} messages, expected at least ${minPerChannel}`);
          json.error_count += 1;
        }
        topics[topic] = json;
      }
      if (openedAt === undefined && status === undefined) {
        errors.push(`no connection to ${url}`);
        status = 2;
      }
      const ok = errors.length === 0 && Object.values(topics).every((t) => t.error_count === 0);
      try {
        client.close();
      } catch {
        // already closed
      }
      resolve({
        report: { url, ok, subprotocol, server, seconds, min_per_channel: minPerChannel, topics, errors },
        status: status ?? (ok ? 0 : 1),
      });
    };

    client.on("open", () => {
      openedAt = performance.now();
      subprotocol = ws.protocol;
      setTimeout(() => finish(), seconds * 1000);
    });
    client.on("serverInfo", (info) => {
      server = { name: info.name, capabilities: info.capabilities, supportedEncodings: info.supportedEncodings };
    });
    client.on("advertise", (channels) => {
      for (const channel of channels) {
        const previous = byTopic[channel.topic];
        if (previous !== undefined && previous.channelId !== undefined) {
          errors.push(`topic ${channel.topic} advertised twice (channels ${previous.channelId}, ${channel.id})`);
          continue;
        }
        let bytes;
        let setupError;
        try {
          bytes = schemaBytes(channel);
        } catch (error) {
          setupError = `schema: ${error.message}`;
        }
        const checker = new ChannelChecker({
          topic: channel.topic,
          messageEncoding: channel.encoding,
          schemaName: channel.schemaName,
          schemaEncoding: schemaEncoding(channel),
          schemaData: bytes,
        });
        if (setupError) {
          checker.setupErrors.push(setupError);
        }
        let entry = previous;
        if (entry === undefined) {
          entry = { report: new TopicReport(checker), firstMs: null };
          byTopic[channel.topic] = entry;
        } else {
          entry.report.checker = checker; // re-advertised after an unadvertise: keep counting on the topic
          entry.report.errors.push(...checker.setupErrors.slice(0, 5 - entry.report.errors.length));
          entry.report.errorCount += checker.setupErrors.length;
        }
        entry.channelId = channel.id;
        entry.subscriptionId = client.subscribe(channel.id);
        bySubscription.set(entry.subscriptionId, entry);
      }
    });
    client.on("unadvertise", (channelIds) => {
      for (const entry of Object.values(byTopic)) {
        if (channelIds.includes(entry.channelId)) {
          entry.channelId = undefined;
          bySubscription.delete(entry.subscriptionId);
        }
      }
    });
    client.on("message", ({ subscriptionId, data }) => {
      const entry = bySubscription.get(subscriptionId);
      if (entry === undefined) {
        errors.push(`message on unknown subscription ${subscriptionId}`);
        return;
      }
      if (entry.firstMs === null) {
        entry.firstMs = Math.round(performance.now() - (openedAt ?? started));
      }
      entry.report.add(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    });
    client.on("error", (error) => {
      if (openedAt === undefined) {
        errors.push(`no connection to ${url}: ${error?.message ?? error}`);
        finish(2);
      } else {
        errors.push(`websocket: ${error?.message ?? error}`);
      }
    });
    client.on("close", () => {
      if (!finished) {
        errors.push("the server closed the connection");
        finish(openedAt === undefined ? 2 : 1);
      }
    });
    // Without any answer, give up after the check's own duration plus a margin.
    setTimeout(() => finish(), (seconds + 10) * 1000);
  });
}

let args;
try {
  args = parseArgs(process.argv.slice(2));
} catch (error) {
  console.error(error.message);
  process.exit(2);
}
run(args).then(({ report, status }) => {
  process.stdout.write(JSON.stringify(report, null, 1) + "\n");
  process.exit(status);
});
