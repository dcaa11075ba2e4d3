// Independent check of a minihumanoid recording with Foxglove's own MCAP library:
// @mcap/core's indexed reader (what Foxglove uses to open a local file), zstd chunks
// decompressed with fzstd, and every message validated against its channel's JSON
// Schema with ajv, or decoded and verified with protobufjs from the FileDescriptorSet its
// protobuf schema carries (the 3D scene). Prints one JSON object on stdout.
//
//   node tests/js/mcap_check.cjs RUN.mcap NODE_MODULES_DIR
"use strict";
const fs = require("node:fs/promises");

async function main() {
  const [file, modules] = process.argv.slice(2);
  const load = (name) => require(require.resolve(name, { paths: [modules] }));
  const { McapIndexedReader } = load("@mcap/core");
  const fzstd = load("fzstd");
  const Ajv = load("ajv").default;
  const protobuf = load("protobufjs");
  const descriptor = load("protobufjs/ext/descriptor");

  const handle = await fs.open(file, "r");
  const size = BigInt((await handle.stat()).size);
  const readable = {
    size: async () => size,
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: { zstd: (data, decompressedSize) => fzstd.decompress(data, new Uint8Array(Number(decompressedSize))) },
  });

  const ajv = new Ajv({ strict: false, allErrors: false });
  const channels = {};
  const validators = {};
  for (const [id, channel] of reader.channelsById) {
    const schema = reader.schemasById.get(channel.schemaId);
    channels[channel.topic] = {
      messageEncoding: channel.messageEncoding,
      schemaName: schema.name,
      schemaEncoding: schema.encoding,
      count: 0,
      invalid: 0,
      firstLogTime: null,
      lastLogTime: null,
    };
    if (schema.encoding === "protobuf") {
      const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
      const type = root.lookupType(schema.name);
      validators[id] = (data) => {
        let problem;
        try {
          problem = type.verify(type.decode(data));
        } catch (error) {
          problem = String(error);
        }
        validators[id].errors = problem;
        return !problem;
      };
    } else {
      const validate = ajv.compile(JSON.parse(new TextDecoder().decode(schema.data)));
      validators[id] = (data) => {
        const ok = validate(JSON.parse(new TextDecoder().decode(data)));
        validators[id].errors = validate.errors;
        return ok;
      };
    }
  }
  let total = 0;
  let firstError = null;
  for await (const message of reader.readMessages({ validateCrcs: true })) {
    const channel = reader.channelsById.get(message.channelId);
    const entry = channels[channel.topic];
    if (!validators[message.channelId](message.data)) {
      entry.invalid += 1;
      firstError ??= { topic: channel.topic, errors: validators[message.channelId].errors };
    }
    entry.count += 1;
    entry.firstLogTime ??= message.logTime.toString();
    entry.lastLogTime = message.logTime.toString();
    total += 1;
  }
  const metadata = {};
  for await (const record of reader.readMetadata()) {
    metadata[record.name] = Object.fromEntries(record.metadata);
  }
  const attachments = [];
  for await (const record of reader.readAttachments()) {
    attachments.push({ name: record.name, mediaType: record.mediaType, size: record.data.length });
  }
  await handle.close();
  process.stdout.write(
    JSON.stringify({
      messages: total,
      statisticsMessageCount: reader.statistics ? reader.statistics.messageCount.toString() : null,
      chunks: reader.chunkIndexes.length,
      compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))],
      channels,
      metadata,
      attachments,
      firstError,
    }),
  );
}

main().catch((error) => {
  process.stderr.write(`${error.stack ?? error}\n`);
  process.exit(1);
});
