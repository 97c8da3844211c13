//! Tests of `grl-robot-bridge`, one binary:
//! - `codec`: the framing against the manual's packets, property tests of the streaming decoder;
//! - `envelope`: the safety envelope and the scripts it guards;
//! - `listen_node`: the controller's replies packet by packet;
//! - `messages`: scripts, status, protocol errors and Ethernet Slave reads, both ways;
//! - `plate`: the ball on the plate against closed forms, the rim, the hole, refused inputs;
//! - `pose`: TM's (Rx, Ry, Rz) ⇄ rotation matrices and quaternions, the gimbal lock.

mod codec;
mod envelope;
mod listen_node;
mod messages;
mod plate;
mod pose;
