package ckm;

import java.io.ByteArrayOutputStream;
import java.io.File;
import java.io.FileInputStream;
import java.io.IOException;
import java.io.InputStream;
import java.io.OutputStream;
import java.net.HttpURLConnection;
import java.net.URL;
import java.net.URLEncoder;
import java.nio.charset.StandardCharsets;
import java.util.ArrayList;
import java.util.LinkedHashMap;
import java.util.List;
import java.util.Map;
import java.util.UUID;

/**
 * Minimal HTTP client for {@code ckm serve} (API: api/openapi.yaml), on java.net only so that the plugin
 * needs nothing but ij.jar. Errors answered as {@code application/problem+json} become {@link CkmException}.
 */
public final class CkmClient {
    private final String base;
    private final String token;

    /** A client for the server at {@code url} (e.g. http://127.0.0.1:8571), with an optional bearer token. */
    public CkmClient(String url, String token) {
        String u = url.trim();
        while (u.endsWith("/")) u = u.substring(0, u.length() - 1);
        if (!u.startsWith("http://") && !u.startsWith("https://")) u = "http://" + u;
        this.base = u;
        this.token = token == null ? "" : token.trim();
    }

    /** The server's base URL. */
    public String url() {
        return base;
    }

    private HttpURLConnection open(String method, String path) throws IOException {
        HttpURLConnection c = (HttpURLConnection) new URL(base + path).openConnection();
        c.setRequestMethod(method);
        c.setConnectTimeout(10000);
        c.setReadTimeout(600000);
        if (!token.isEmpty()) c.setRequestProperty("Authorization", "Bearer " + token);
        return c;
    }

    private static byte[] readAll(InputStream in) throws IOException {
        ByteArrayOutputStream out = new ByteArrayOutputStream();
        if (in == null) return out.toByteArray();
        try {
            byte[] buf = new byte[1 << 16];
            int n;
            while ((n = in.read(buf)) > 0) out.write(buf, 0, n);
        } finally {
            in.close();
        }
        return out.toByteArray();
    }

    /** The response body; throws CkmException (with the problem+json detail) for a status ≥ 400. */
    private static byte[] body(HttpURLConnection c) throws IOException {
        int code = c.getResponseCode();
        if (code >= 400) {
            String text = new String(readAll(c.getErrorStream()), StandardCharsets.UTF_8);
            String detail = text.trim();
            String title = c.getResponseMessage();
            try {
                Object o = Json.parse(text);
                if (o instanceof Map) {
                    Map<?, ?> m = (Map<?, ?>) o;
                    if (m.get("detail") != null) detail = String.valueOf(m.get("detail"));
                    if (m.get("title") != null) title = String.valueOf(m.get("title"));
                }
            } catch (IllegalArgumentException e) {
                // not JSON: keep the text
            }
            throw new CkmException(code, title, detail);
        }
        return readAll(c.getInputStream());
    }

    private Map<String, Object> json(HttpURLConnection c) throws IOException {
        Object o = Json.parse(new String(body(c), StandardCharsets.UTF_8));
        if (!(o instanceof Map)) throw new IOException("the server's answer is not a JSON object");
        @SuppressWarnings("unchecked")
        Map<String, Object> m = (Map<String, Object>) o;
        return m;
    }

    /** GET a JSON object. */
    public Map<String, Object> getJson(String path) throws IOException {
        return json(open("GET", path));
    }

    /** GET raw bytes. */
    public byte[] getBytes(String path) throws IOException {
        return body(open("GET", path));
    }

    /** DELETE a resource (cancels a queued or running job). */
    public void delete(String path) throws IOException {
        body(open("DELETE", path));
    }

    /** Percent-encode a query value. */
    public static String enc(String s) {
        try {
            return URLEncoder.encode(s, "UTF-8");
        } catch (java.io.UnsupportedEncodingException e) {
            throw new IllegalStateException(e);
        }
    }

    /**
     * POST /v1/jobs: the text fields, then the frames (TIFF) from {@code tiff} or, when null, streamed from
     * {@code file}. Returns the job's JSON ({@code id}, {@code frames_total}, ...).
     */
    public Map<String, Object> submitJob(Map<String, String> fields, byte[] tiff, File file) throws IOException {
        String b = UUID.randomUUID().toString().replace("-", "");
        StringBuilder head = new StringBuilder();
        for (Map.Entry<String, String> f : fields.entrySet()) {
            head.append("--").append(b).append("\r\nContent-Disposition: form-data; name=\"")
                .append(f.getKey()).append("\"\r\n\r\n").append(f.getValue()).append("\r\n");
        }
        String name = file != null ? file.getName().replace("\"", "") : "frames.tif";
        head.append("--").append(b).append("\r\nContent-Disposition: form-data; name=\"frames\"; filename=\"")
            .append(name).append("\"\r\nContent-Type: image/tiff\r\n\r\n");
        byte[] h = head.toString().getBytes(StandardCharsets.UTF_8);
        byte[] t = ("\r\n--" + b + "--\r\n").getBytes(StandardCharsets.UTF_8);
        long size = tiff != null ? tiff.length : file.length();
        HttpURLConnection c = open("POST", "/v1/jobs");
        c.setDoOutput(true);
        c.setRequestProperty("Content-Type", "multipart/form-data; boundary=" + b);
        c.setFixedLengthStreamingMode(h.length + size + t.length);
        OutputStream out = c.getOutputStream();
        try {
            out.write(h);
            if (tiff != null) {
                out.write(tiff);
            } else {
                InputStream in = new FileInputStream(file);
                try {
                    byte[] buf = new byte[1 << 20];
                    int n;
                    while ((n = in.read(buf)) > 0) out.write(buf, 0, n);
                } finally {
                    in.close();
                }
            }
            out.write(t);
        } finally {
            out.close();
        }
        return json(c);
    }

    /** The newest calibration in state done, or null when there is none. */
    public String newestDoneCalibration() throws IOException {
        Object list = getJson("/v1/calibrations").get("calibrations");
        if (list instanceof List) {
            for (Object o : (List<?>) list) {
                if (o instanceof Map && "done".equals(((Map<?, ?>) o).get("state"))) {
                    return String.valueOf(((Map<?, ?>) o).get("id"));
                }
            }
        }
        return null;
    }

    /** A parsed ThunderSTORM CSV: header texts (unquoted) and rows of numbers. */
    public static final class Table {
        /** Column headers as in the CSV ("x [nm]", ...). */
        public final String[] headers;
        /** Values, rows × columns (NaN, ±Infinity as written by CKM). */
        public final List<double[]> rows;

        Table(String[] headers, List<double[]> rows) {
            this.headers = headers;
            this.rows = rows;
        }
    }

    /** Parse CKM's ThunderSTORM CSV (quoted headers, numbers with '.', NaN/Infinity/-Infinity). */
    public static Table parseCsv(String text) throws IOException {
        String[] lines = text.split("\r?\n");
        if (lines.length == 0 || lines[0].trim().isEmpty()) throw new IOException("empty CSV from the server");
        String[] hs = lines[0].split(",", -1);
        for (int i = 0; i < hs.length; i++) hs[i] = hs[i].trim().replaceAll("^\"|\"$", "");
        List<double[]> rows = new ArrayList<double[]>();
        for (int l = 1; l < lines.length; l++) {
            if (lines[l].isEmpty()) continue;
            String[] f = lines[l].split(",", -1);
            if (f.length != hs.length) {
                throw new IOException("CSV line " + (l + 1) + " has " + f.length + " fields, header " + hs.length);
            }
            double[] r = new double[f.length];
            for (int i = 0; i < f.length; i++) {
                String s = f[i].trim();
                try {
                    r[i] = s.isEmpty() ? Double.NaN : Double.parseDouble(s);
                } catch (NumberFormatException e) {
                    throw new IOException("CSV line " + (l + 1) + ": not a number: " + s);
                }
            }
            rows.add(r);
        }
        return new Table(hs, rows);
    }

    /** Build an ordered field map. */
    public static Map<String, String> fields(String... kv) {
        Map<String, String> m = new LinkedHashMap<String, String>();
        for (int i = 0; i + 1 < kv.length; i += 2) m.put(kv[i], kv[i + 1]);
        return m;
    }
}
