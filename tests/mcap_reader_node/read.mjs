// Reads one MCAP with @mcap/core (indexed reader: summary, chunk indexes, CRCs), its chunks
// decompressed by @mcap/support, and decodes every message by its channel's encodings:
// json messages are parsed and validated against the channel's jsonschema with ajv,
// protobuf ones decoded with the schema's descriptors (protobufjs via @mcap/support).
// Prints one JSON object: per topic the schema name, encodings, message count, messages
// that decoded and validated, the first validation error, and the first and last message.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";
import Ajv from "ajv";

const path = process.argv[2];
const fh = await open(path, "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await fh.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
const ajv = new Ajv({ strict: false, allErrors: false });
const text = new TextDecoder();
const decoders = new Map();
const topics = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  const t = (topics[ch.topic] = { schema: schema?.name ?? null, schema_encoding: schema?.encoding ?? null,
    message_encoding: ch.messageEncoding, count: 0, decoded: 0, error: null, first: null, last: null });
  if (ch.messageEncoding === "json" && schema?.encoding === "jsonschema") {
    const validate = ajv.compile(JSON.parse(text.decode(schema.data)));
    decoders.set(id, (data) => {
      const msg = JSON.parse(text.decode(data));
      if (!validate(msg)) throw new Error(ajv.errorsText(validate.errors));
      return msg;
    });
  } else if (ch.messageEncoding === "protobuf" && schema?.encoding === "protobuf") {
    const type = protobufFromBinaryDescriptor(schema.data).lookupType(schema.name);
    decoders.set(id, (data) => type.toObject(type.decode(data), { longs: Number }));
  } else {
    t.error = `no decoder for ${ch.messageEncoding} / ${schema?.encoding}`;
  }
}
for await (const m of reader.readMessages()) {
  const ch = reader.channelsById.get(m.channelId);
  const t = topics[ch.topic];
  t.count++;
  const dec = decoders.get(m.channelId);
  if (!dec) continue;
  try {
    const msg = dec(m.data);
    t.decoded++;
    if (t.first === null) t.first = msg;
    t.last = msg;
    t.last_log_time = m.logTime.toString();
  } catch (e) {
    t.error ??= `message ${t.count}: ${e.message}`;
  }
}
const md = {};
for await (const r of reader.readMetadata()) md[r.name] = Object.fromEntries(r.metadata);
const att = [];
for await (const a of reader.readAttachments()) att.push({ name: a.name, media_type: a.mediaType, bytes: a.data.length });
// the URDF is large: keep its length, not its text
for (const t of Object.values(topics)) for (const k of ["first", "last"]) if (t[k]?.data?.length > 200) t[k] = { data_chars: t[k].data.length };
console.log(JSON.stringify({ topics, metadata: md, attachments: att,
  start_ns: reader.statistics?.messageStartTime?.toString(), end_ns: reader.statistics?.messageEndTime?.toString() }));
await fh.close();
