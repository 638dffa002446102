// Validate one .glb or .gltf with the Khronos glTF validator (the npm package
// gltf-validator that tools/setup_node.sh installs in .node/) and print its JSON report.
// Usage: node gltf_validate.cjs VALIDATOR_PACKAGE_DIR FILE
const fs = require("fs");
const path = require("path");
const validator = require(process.argv[2]);
const file = path.resolve(process.argv[3]);

validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
    uri: path.basename(file),
    maxIssues: 1000,
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)),
                    (error, data) => (error ? reject(error) : resolve(new Uint8Array(data))));
    }),
}).then((report) => {
    process.stdout.write(JSON.stringify(report));
}).catch((error) => {
    process.stderr.write(`validator failed: ${error}\n`);
    process.exit(2);
});
