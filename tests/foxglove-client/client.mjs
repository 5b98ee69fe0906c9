// Connect to a Foxglove WebSocket server with the protocol's own client library
// (@foxglove/ws-protocol, over the `ws` package), subscribe to every channel it advertises and
// count the messages of each. Prints one JSON line and exits:
//   {"offered", "subprotocol", "serverInfo", "channels": {topic: schemaName}, "messages": {topic: count}}
// or {"offered", "error"} when the connection fails (exit code 1). While nothing listens yet
// (ECONNREFUSED) it tries again every 200 ms until the deadline, so it can be started before
// the server.
//
//   node client.mjs URL SUBPROTOCOL|default WANTED_CHANNELS DEADLINE_S
// "default" offers FoxgloveClient.SUPPORTED_SUBPROTOCOL, the library's own default.
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol; // a CommonJS package: its named exports come through the default one

const [url, offered, wantedArg, deadlineArg] = process.argv.slice(2);
const subprotocol = offered === "default" ? FoxgloveClient.SUPPORTED_SUBPROTOCOL : offered;
const wanted = Number(wantedArg);
const end = Date.now() + Number(deadlineArg) * 1000;
const deadline = setTimeout(() => finish(new Error("deadline passed")), Number(deadlineArg) * 1000);
const channels = {};
const messages = {};
const topicOfSubscription = new Map();
let serverInfo = null;
let done = false;
let ws = null;
let client = null;

function finish(error) {
  if (done) return;
  done = true;
  clearTimeout(deadline);
  const out = error
    ? { offered: subprotocol, error: String(error.message ?? error) }
    : { offered: subprotocol, subprotocol: ws.protocol, serverInfo, channels, messages };
  process.stdout.write(JSON.stringify(out) + "\n");
  try {
    client?.close();
  } catch {
    // already closed
  }
  process.exit(error ? 1 : 0);
}

function connect() {
  ws = new WebSocket(url, [subprotocol]);
  client = new FoxgloveClient({ ws });
  ws.on("unexpected-response", (_req, res) => finish(new Error(`HTTP ${res.statusCode} for subprotocol ${subprotocol}`)));
  client.on("error", (err) => {
    if (err?.code === "ECONNREFUSED" && serverInfo === null && Date.now() + 200 < end) {
      setTimeout(connect, 200);
    } else {
      finish(err);
    }
  });
  client.on("serverInfo", (info) => {
    serverInfo = { name: info.name, capabilities: info.capabilities };
  });
  client.on("advertise", (advertised) => {
    for (const ch of advertised) {
      channels[ch.topic] = ch.schemaName;
      messages[ch.topic] ??= 0;
      topicOfSubscription.set(client.subscribe(ch.id), ch.topic);
    }
  });
  client.on("message", ({ subscriptionId }) => {
    const topic = topicOfSubscription.get(subscriptionId);
    if (topic !== undefined) messages[topic] += 1;
    const counts = Object.values(messages);
    if (counts.length >= wanted && counts.every((n) => n > 0)) finish();
  });
  client.on("close", () => {
    if (serverInfo !== null) finish(new Error("the server closed the connection"));
  });
}

connect();
