package ckm;

import java.io.IOException;

/** An error answered by the CKM server (problem+json: status, title, detail) or a failed job. */
public final class CkmException extends IOException {
    private static final long serialVersionUID = 1L;
    /** HTTP status (0 for a job that failed or was cancelled). */
    public final int status;
    /** The problem's title. */
    public final String title;
    /** The problem's detail: what is wrong. */
    public final String detail;

    /** An error with the problem's fields. */
    public CkmException(int status, String title, String detail) {
        super((status > 0 ? status + " " : "") + (title == null ? "" : title) + ": " + detail);
        this.status = status;
        this.title = title;
        this.detail = detail;
    }
}
