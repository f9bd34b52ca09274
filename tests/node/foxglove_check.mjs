// Decoding and validation shared by check_mcap.mjs and check_ws.mjs.
//
// A channel is decoded the way Foxglove's own tools do it: protobuf with protobufjs from the channel's
// FileDescriptorSet (@mcap/support), JSON with JSON.parse. Messages on `foxglove.*` schemas are then checked
// against the official definitions of @foxglove/schemas (and, for JSON, its official JSON schemas too);
// messages with a `jsonschema` schema (laif.*) are validated against their channel's own schema with ajv.
import { createRequire } from "node:module";

import Ajv2020Module from "ajv/dist/2020.js";
import AjvModule from "ajv";
import { protobufFromBinaryDescriptor } from "@mcap/support";

const require = createRequire(import.meta.url);
const { foxgloveMessageSchemas } = require("@foxglove/schemas/internal");
const officialJsonSchemas = require("@foxglove/schemas/jsonschema");

const Ajv2020 = Ajv2020Module.default ?? Ajv2020Module;
const Ajv = AjvModule.default ?? AjvModule;

/** How many errors of one topic are kept (the rest are counted only). */
export const MAX_ERRORS_PER_TOPIC = 5;

const PROTO_SCALARS = {
  float64: ["double"],
  int32: ["int32", "sint32", "sfixed32"],
  uint32: ["uint32", "fixed32"],
  boolean: ["bool"],
  string: ["string"],
  bytes: ["bytes"],
};
const BASE64 = /^(?:[A-Za-z0-9+/]{4})*(?:[A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$/;

/** The official definition of a `foxglove.X` schema name, or undefined. */
export function foxgloveDefinition(schemaName) {
  if (!schemaName?.startsWith("foxglove.")) {
    return undefined;
  }
  return foxgloveMessageSchemas[schemaName.slice("foxglove.".length)];
}

function jsonSchemaValidator(schema) {
  // pydantic writes draft 2020-12 schemas (without $schema); the official foxglove ones are draft-07-like.
  const draft07 = typeof schema.$schema === "string" && schema.$schema.includes("draft-07");
  const ajv = draft07
    ? new Ajv({ strict: false, allErrors: false, validateFormats: false })
    : new Ajv2020({ strict: false, allErrors: false, validateFormats: false });
  return ajv.compile(schema);
}

function ajvErrorText(validate) {
  return (validate.errors ?? [])
    .slice(0, 3)
    .map((e) => `${e.instancePath || "/"} ${e.message}${e.params ? " " + JSON.stringify(e.params) : ""}`)
    .join("; ");
}

/** Compares a protobufjs Type with the official definition: field names, numbers, types, repetition. */
function checkDescriptor(type, definition, path, errors, seen = new Set()) {
  const expectedName = definition.protoEquivalent ? `.${definition.protoEquivalent}` : `.foxglove.${definition.name}`;
  if (seen.has(expectedName)) {
    return;
  }
  seen.add(expectedName);
  if (type.fullName !== expectedName) {
    errors.push(`${path}: descriptor type ${type.fullName}, expected ${expectedName}`);
    return;
  }
  if (definition.protoEquivalent) {
    return; // google.protobuf.Timestamp / Duration: well-known types, not foxglove's
  }
  const byName = new Map(type.fieldsArray.map((field) => [field.name, field]));
  for (const name of byName.keys()) {
    if (!definition.fields.some((f) => f.name === name)) {
      errors.push(`${path}.${name}: field not in the official foxglove.${definition.name}`);
    }
  }
  for (const expected of definition.fields) {
    const field = byName.get(expected.name);
    const where = `${path}.${expected.name}`;
    if (field === undefined) {
      errors.push(`${where}: missing from the descriptor`);
      continue;
    }
    field.resolve();
    if (expected.protobufFieldNumber !== undefined && field.id !== expected.protobufFieldNumber) {
      errors.push(`${where}: field number ${field.id}, expected ${expected.protobufFieldNumber}`);
    }
    if (Boolean(field.repeated) !== Boolean(expected.array)) {
      errors.push(`${where}: repeated=${Boolean(field.repeated)}, expected ${Boolean(expected.array)}`);
    }
    const kind = expected.type;
    if (kind.type === "primitive") {
      if (!PROTO_SCALARS[kind.name].includes(field.type)) {
        errors.push(`${where}: type ${field.type}, expected ${kind.name}`);
      }
    } else if (kind.type === "enum") {
      const values = field.resolvedType?.values;
      if (values === undefined || field.resolvedType.fieldsArray !== undefined) {
        errors.push(`${where}: type ${field.type}, expected enum ${kind.enum.name}`);
      } else {
        for (const v of kind.enum.values) {
          if (values[v.name] !== v.value) {
            errors.push(`${where}: enum ${field.type} lacks ${v.name}=${v.value}`);
          }
        }
      }
    } else if (field.resolvedType?.fieldsArray === undefined) {
      errors.push(`${where}: type ${field.type}, expected message ${kind.schema.name}`);
    } else {
      checkDescriptor(field.resolvedType, kind.schema, `${path}.${expected.name}`, errors, seen);
    }
  }
}

function isPlainObject(value) {
  return typeof value === "object" && value !== null && !Array.isArray(value) && !(value instanceof Uint8Array);
}

function checkTime(definition, value, path, mode, errors) {
  // protobuf: google.protobuf.Timestamp/Duration {seconds, nanos}; JSON: foxglove's {sec, nsec}.
  const [secKey, nsecKey] = mode === "protobuf" ? ["seconds", "nanos"] : ["sec", "nsec"];
  for (const key of Object.keys(value)) {
    if (key !== secKey && key !== nsecKey) {
      errors.push(`${path}.${key}: unknown field of a ${definition.name}`);
    }
  }
  const sec = value[secKey] ?? 0;
  const nsec = value[nsecKey] ?? 0;
  const timestamp = definition.name === "Timestamp";
  if (!Number.isInteger(sec) || (timestamp ? sec < 0 || sec > 0xffffffff : Math.abs(sec) > 0x7fffffff)) {
    errors.push(`${path}.${secKey}: ${JSON.stringify(sec)} is not a valid ${definition.name} seconds value`);
  }
  const nsecOk = timestamp || mode === "json" ? nsec >= 0 && nsec <= 999999999 : Math.abs(nsec) <= 999999999;
  if (!Number.isInteger(nsec) || !nsecOk) {
    errors.push(`${path}.${nsecKey}: ${JSON.stringify(nsec)} is not a valid nanoseconds value`);
  }
}

function checkValue(field, value, path, mode, errors) {
  const kind = field.type;
  if (kind.type === "primitive") {
    switch (kind.name) {
      case "float64":
        if (typeof value !== "number") {
          errors.push(`${path}: ${typeof value}, expected a number`);
        } else if (!Number.isFinite(value)) {
          errors.push(`${path}: ${value} is not finite`);
        }
        return;
      case "int32":
      case "uint32": {
        const [lo, hi] = kind.name === "int32" ? [-0x80000000, 0x7fffffff] : [0, 0xffffffff];
        if (!Number.isInteger(value) || value < lo || value > hi) {
          errors.push(`${path}: ${JSON.stringify(value)} is not a ${kind.name}`);
        }
        return;
      }
      case "boolean":
      case "string":
        if (typeof value !== kind.name) {
          errors.push(`${path}: ${typeof value}, expected a ${kind.name}`);
        }
        return;
      case "bytes":
        if (mode === "protobuf") {
          if (!(value instanceof Uint8Array)) {
            errors.push(`${path}: expected bytes`);
          }
        } else if (typeof value !== "string" || !BASE64.test(value)) {
          errors.push(`${path}: expected a base64 string`);
        }
        return;
    }
  } else if (kind.type === "enum") {
    if (!kind.enum.values.some((v) => v.value === value)) {
      errors.push(`${path}: ${JSON.stringify(value)} is not a value of enum ${kind.enum.name}`);
    }
  } else if (value === null && mode === "protobuf") {
    // an unset nested message in proto3: the reader uses its default
  } else if (!isPlainObject(value)) {
    errors.push(`${path}: ${value === null ? "null" : typeof value}, expected a ${kind.schema.name} object`);
  } else {
    checkMessage(kind.schema, value, path, mode, errors, false);
  }
}

/**
 * Checks a decoded message against an official foxglove definition, recursively: every field present has
 * the right type (numbers, integer ranges, strings, bytes, enums, nested messages, arrays and their fixed
 * lengths), and there are no unknown fields. mode: "protobuf" (protobufjs toObject output) or "json".
 * In JSON, extra top-level fields are allowed, as the official JSON schemas allow them (no
 * additionalProperties: false) and Foxglove ignores them: laif's own JSON images carry their stamp and camera.
 */
export function checkMessage(definition, value, path, mode, errors, topLevel = true) {
  if (!isPlainObject(value)) {
    errors.push(`${path}: expected a ${definition.name} object`);
    return;
  }
  if (definition.protoEquivalent) {
    checkTime(definition, value, path, mode, errors);
    return;
  }
  for (const key of Object.keys(value)) {
    if (!(mode === "json" && topLevel) && !definition.fields.some((f) => f.name === key)) {
      errors.push(`${path}.${key}: unknown field of foxglove.${definition.name}`);
    }
  }
  for (const field of definition.fields) {
    const value_ = value[field.name];
    const where = `${path}.${field.name}`;
    if (value_ === undefined) {
      continue;
    }
    if (field.array) {
      if (!Array.isArray(value_) && !(field.type.name !== "bytes" && ArrayBuffer.isView(value_))) {
        errors.push(`${where}: expected an array`);
        continue;
      }
      if (typeof field.array === "number" && value_.length !== field.array) {
        errors.push(`${where}: ${value_.length} elements, expected ${field.array}`);
      }
      for (let i = 0; i < value_.length && i < 10000; i++) {
        checkValue(field, value_[i], `${where}[${i}]`, mode, errors);
      }
    } else {
      checkValue(field, value_, where, mode, errors);
    }
  }
}

/**
 * A decoder and validator of one channel.
 * channel: {topic, messageEncoding, schemaName, schemaEncoding, schemaData (Uint8Array)}.
 * After construction, `setupErrors` lists what is wrong with the channel itself (undecodable descriptor,
 * descriptor not matching the official definition, ...); check(bytes) returns the errors of one message.
 */
export class ChannelChecker {
  constructor({ topic, messageEncoding, schemaName, schemaEncoding, schemaData }) {
    this.topic = topic;
    this.messageEncoding = messageEncoding;
    this.schemaName = schemaName ?? "";
    this.schemaEncoding = schemaEncoding ?? "";
    this.definition = foxgloveDefinition(this.schemaName);
    this.setupErrors = [];
    this.decode = undefined;
    this.validateJson = undefined;
    this.validateOfficialJson = undefined;
    try {
      this.#setup(schemaData ?? new Uint8Array());
    } catch (error) {
      this.setupErrors.push(`schema: ${error.message ?? error}`);
      this.decode = undefined;
    }
    if (this.schemaName.startsWith("foxglove.") && this.definition === undefined) {
      this.setupErrors.push(`schema: ${this.schemaName} is not an official foxglove schema`);
    }
  }

  #setup(schemaData) {
    if (this.messageEncoding === "protobuf") {
      if (this.schemaEncoding !== "protobuf") {
        throw new Error(`protobuf messages with a ${JSON.stringify(this.schemaEncoding)} schema`);
      }
      const root = protobufFromBinaryDescriptor(schemaData);
      const type = root.lookupType(this.schemaName);
      this.decode = (bytes) =>
        type.toObject(type.decode(bytes), { longs: Number, enums: Number, defaults: true, arrays: true });
      if (this.definition) {
        checkDescriptor(type, this.definition, this.schemaName, this.setupErrors);
      }
    } else if (this.messageEncoding === "json") {
      const decoder = new TextDecoder("utf-8", { fatal: true });
      this.decode = (bytes) => JSON.parse(decoder.decode(bytes));
      if (this.schemaEncoding === "jsonschema") {
        const schema = JSON.parse(new TextDecoder().decode(schemaData));
        this.validateJson = jsonSchemaValidator(schema);
        if (this.definition) {
          this.#checkJsonSchemaOfFoxglove(schema);
        }
      } else if (this.schemaEncoding !== "") {
        throw new Error(`json messages with a ${JSON.stringify(this.schemaEncoding)} schema`);
      }
      if (this.definition) {
        const official = officialJsonSchemas[this.definition.name];
        if (official) {
          this.validateOfficialJson = jsonSchemaValidator(official);
        }
      }
    } else if (this.definition) {
      throw new Error(`message encoding ${JSON.stringify(this.messageEncoding)} is not checked`);
    }
  }

  #checkJsonSchemaOfFoxglove(schema) {
    // Foxglove reads JSON bytes fields as base64 only when the schema says so (e.g. CompressedImage.data).
    for (const field of this.definition.fields) {
      if (field.type.type === "primitive" && field.type.name === "bytes" && !field.array) {
        const property = schema.properties?.[field.name];
        if (property?.contentEncoding !== "base64") {
          this.setupErrors.push(`schema: ${field.name} lacks contentEncoding: base64`);
        }
      }
    }
  }

  /** The errors of one message (empty: decoded and valid). */
  check(bytes) {
    if (this.decode === undefined) {
      return []; // not decodable here: the reason is in setupErrors (or the channel is not checked)
    }
    let value;
    try {
      value = this.decode(bytes);
    } catch (error) {
      return [`decode: ${error.message ?? error}`];
    }
    const errors = [];
    if (this.validateJson && !this.validateJson(value)) {
      errors.push(`jsonschema: ${ajvErrorText(this.validateJson)}`);
    }
    if (this.validateOfficialJson && !this.validateOfficialJson(value)) {
      errors.push(`official jsonschema: ${ajvErrorText(this.validateOfficialJson)}`);
    }
    if (this.definition) {
      checkMessage(this.definition, value, this.schemaName, this.messageEncoding, errors);
    }
    return errors;
  }
}

/** The per-topic tally that both checkers print. */
export class TopicReport {
  constructor(checker) {
    this.checker = checker;
    this.messages = 0;
    this.decoded = 0;
    this.failed = 0;
    this.errors = [...checker.setupErrors];
    this.errorCount = checker.setupErrors.length;
  }

  add(bytes) {
    this.messages += 1;
    if (this.checker.decode === undefined) {
      return;
    }
    const errors = this.checker.check(bytes);
    if (!errors.some((e) => e.startsWith("decode:"))) {
      this.decoded += 1;
    }
    if (errors.length) {
      this.failed += 1;
      this.errorCount += errors.length;
      for (const e of errors) {
        if (this.errors.length < MAX_ERRORS_PER_TOPIC) {
          this.errors.push(`message ${this.messages - 1}: ${e}`);
        }
      }
    }
  }

  get ok() {
    return this.errorCount === 0;
  }

  toJSON() {
    return {
      schema: this.checker.schemaName,
      schema_encoding: this.checker.schemaEncoding,
      encoding: this.checker.messageEncoding,
      checked: this.checker.definition !== undefined || this.checker.validateJson !== undefined,
      messages: this.messages,
      decoded: this.decoded,
      failed: this.failed,
      error_count: this.errorCount,
      errors: this.errors,
    };
  }
}
