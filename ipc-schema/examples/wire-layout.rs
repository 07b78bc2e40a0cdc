//! Prints the wire layout JSON: `cargo run -p matching-ipc-schema --example wire-layout >
//! ipc-schema/wire-layout.json` after a schema change.

fn main() {
    print!("{}", matching_ipc_schema::layout::wire_layout_json());
}
