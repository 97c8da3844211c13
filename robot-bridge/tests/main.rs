//! Tests of `grl-robot-bridge`, one binary:
//! - `emulator`: the emulator over TCP byte for byte, motion in time against the trapezoid rule;
//! - `conformance`: the emulator as another driver meets it (ids per connection, blocking tags and
//!   timeouts, joint and line motion, pause and resume);
//! - `camera_sim`: the emulator's camera model — lost frames, latency and noise against their
//!   settings, presets, refused settings;
//! - `emulator_cli`: the `tm-emulator` command line (list options, comma and space forms);
//! - `ros2_arm`: the ROS 2 arm backend against the emulator's ROS 2 arm simulator over Zenoh —
//!   the envelope on the wire, a stale pose as a loss, Ctrl-C; the bridge's own topics decoded;
//! - `safety`: whatever a (fake) server answers, every pose on the wire is inside the envelope;
//! - `tm_client`: the async clients against the emulator and against misbehaving fake servers;
//! - `support`: shared setup (emulator on ephemeral ports, a raw TCP client, framing by hand);
//! - `codec`: the framing against the manual's packets, property tests of the streaming decoder;
//! - `envelope`: the safety envelope and the scripts it guards;
//! - `ethernet_slave`: the emulator's Ethernet Slave over TCP — reads, writes, JSON, codes;
//! - `fuzz`: property tests of the TOML configuration with random keys and values;
//! - `listen_node`: the controller's replies packet by packet;
//! - `messages`: scripts, status, protocol errors and Ethernet Slave reads, both ways;
//! - `plate`: the ball on the plate against closed forms, the rim, the hole, refused inputs;
//! - `pose`: TM's (Rx, Ry, Rz) ⇄ rotation matrices and quaternions, the gimbal lock.

mod camera_sim;
mod codec;
mod conformance;
mod emulator;
mod emulator_cli;
mod envelope;
mod ethernet_slave;
mod fuzz;
mod listen_node;
mod messages;
mod plate;
mod pose;
mod ros2_arm;
mod safety;
mod support;
mod tm_client;
